"""Every number of a results page comes from a committed file (tests/test_docs.py runs this check).

A page is split into sections at its headings; a paragraph or table row that cites a file is a unit of
its own. Each unit cites its files: ``docs/results/NAME.json`` (or ``NAME.{json,png}``, ``results/NAME.json``).
Every number written literally in the section's prose and tables must equal a number of a cited file at
the precision it is printed with (read by the unit printed after it: % as a fraction, m → cm / mm,
s → ms), a thesis value those files record (their ``thesis`` entries), or one of
``docs/thesis_values.json``. Numbers that are not results are not checked: references (Eq. 6.6,
Fig. 3.2, Table 6.1, Section 7.4, Alg. 4, Chapter 3, (6.6), issue 11, a table row's leading section
numbers), numbers inside code spans and code blocks (commands, file names), the values the page macros
insert (``{{ table(...) }}``, ``{{ value(...) }}``, ``{{ include(...) }}``: generated at build time), small
counts (0–10) and the fixed words of :data:`WORDS`.

Run ``python docs/numbers.py docs/PAGE.md`` to list the numbers of a page that no cited file holds.
"""

from __future__ import annotations

import bisect
import json
import math
import re
import sys
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
THESIS = ROOT / "docs" / "thesis_values.json"

#: Lists longer than this are raw per-repetition / per-target data: a summary number is not looked up in them.
RAW_LIST = 24
#: Unit conversions between a file's SI value and a printed one, by the unit printed after the number (within
#: the next few characters, e.g. "(11.3, −5.0) cm"); a number without a unit is compared as stored.
UNITS = {"%": (1.0, 100.0), "cm": (1.0, 100.0), "mm": (1.0, 1000.0), "ms": (1.0, 1000.0), "µs": (1.0, 1e6),
         "GB": (1.0, 1e-9)}
_UNIT = re.compile(r"[^|;:\n]{0,22}?(?<![\w])(%|cm|mm|ms|µs|GB)(?![\w])")
#: Phrases whose numbers are not results (the machine, the reader's commands).
WORDS = (
    r"\d+[- ]cores?", r"\d+ shared cores", r"Python ≥ \d+\.\d+", r"\d+ threads?", r"torch[<>=]+[\d.]+",
    r"\d+-D\b", r"\d+D\b", r"\d+-DoF", r"\d+-DOF", r"\d+-joint", r"float\d+", r"\d+ × \d+ grid",
)
_REFNUM = r"(?:[A-Z]\.)?\d+(?:\.\d+)*"
_REF = re.compile(
    r"(?:Eqs?\.|Equations?|Figs?\.|Figures?|Tables?|Sections?|Sec\.|Algs?\.|Algorithms?|Chapters?|Theorem|issues?"
    rf"|items?|Appendix)\s*\(?{_REFNUM}\)?(?:\s*(?:,|–|-|/|and|&)\s*\(?{_REFNUM}\)?)*")
_EQREF = re.compile(r"\((?:[2-8A]\.\d{1,2})(?:\s*[–-]\s*(?:[2-8A]\.)?\d{1,2})?\)(?:\s*[–-]\s*\([2-8A]\.\d{1,2}\))?")
#: a table cell that starts with thesis section numbers ("| 3.5.1 IK", "| 5.1–5.3, 5.4, Figs. ...")
_CELL_SECTION = re.compile(r"(?m)(^\|\s*)[2-8](?:\.\d+)+(?:\s*[–,]\s*[2-8]?(?:\.\d+)+)*")
_NUMBER = re.compile(r"(?<![\w.])[-−]?\d+(?:[.,]\d+)?(?:e[-−+]?\d+)?(?![\w])")
_MACRO = re.compile(r"\{\{.*?\}\}", re.S)
_CITE = re.compile(r"(?:docs/)?results/([A-Za-z0-9_]+)(?:\.\{?json|\.\{json,png\})")
_CITE_BARE = re.compile(r"`([A-Za-z0-9_]+)\.(?:json|\{json,png\})`")


def _leaves(obj, out: list, top: bool = True) -> None:
    if isinstance(obj, bool):
        return
    if isinstance(obj, (int, float)):
        if math.isfinite(obj):
            out.append(float(obj))
    elif isinstance(obj, dict):
        for v in obj.values():
            _leaves(v, out, False)
    elif isinstance(obj, list):
        if len(obj) <= RAW_LIST:
            for v in obj:
                _leaves(v, out, False)
    elif isinstance(obj, str):
        # numbers quoted in a file's own text entries (e.g. "protocol" notes) are the file's too
        for m in _NUMBER.finditer(obj):
            out.append(abs(_parse(m.group())))


@cache
def file_values(name: str) -> tuple[float, ...]:
    """The numbers of ``docs/results/NAME.json`` (summary values; raw lists longer than :data:`RAW_LIST`
    skipped), as absolute values."""
    path = RESULTS / f"{name}.json"
    if not path.exists():
        raise FileNotFoundError(f"cited file docs/results/{name}.json does not exist")
    out: list[float] = []
    _leaves(json.loads(path.read_text()), out)
    return tuple(sorted({abs(v) for v in out}))


def _parse(token: str) -> float:
    return float(token.replace("−", "-").replace(",", "."))


def _decimals(token: str) -> int:
    body = token.replace("−", "").replace("-", "").split("e")[0]
    return len(body.split(".")[1]) if "." in body else 0


def matches(token: str, values: tuple[float, ...], scales: tuple[float, ...] = (1.0,)) -> bool:
    """``token`` printed from one of ``values`` (rounded to its decimals, at one of ``scales``)."""
    x = abs(_parse(token))
    if "e" in token.lower():
        tol = abs(x) * 0.05 + 1e-300
    else:
        tol = 0.5 * 10 ** (-_decimals(token)) * (1 + 1e-9) + 1e-12
    for s in scales:
        lo, hi = (x - tol) / s, (x + tol) / s
        i = bisect.bisect_left(values, lo)
        if i < len(values) and values[i] <= hi:
            return True
    return False


def strip(text: str) -> str:
    """The prose of a page: code, macros, links' targets, images, references and fixed words removed."""
    text = re.sub(r"```.*?```", " ", text, flags=re.S)
    text = re.sub(r"<!--.*?-->", " ", text, flags=re.S)
    text = _MACRO.sub(" ", text)
    text = re.sub(r"``.*?``|`[^`\n]*`", " ", text)
    text = re.sub(r"!\[[^\]]*\]\([^)]*\)", " ", text)
    text = re.sub(r"\]\([^)]*\)", "] ", text)
    text = _CELL_SECTION.sub(r"\1 ", text)
    text = _REF.sub(" ", text)
    text = _EQREF.sub(" ", text)
    for w in WORDS:
        text = re.sub(w, " ", text)
    return text


def sections(text: str) -> list[tuple[str, str]]:
    """(heading, body) of each section of a Markdown page."""
    text = re.sub(r"```.*?```", lambda m: m.group().replace("#", "＃"), text, flags=re.S)
    parts = re.split(r"^(#{1,6} .*)$", text, flags=re.M)
    out = [("(top)", parts[0])]
    for i in range(1, len(parts), 2):
        out.append((parts[i].strip(), parts[i + 1]))
    return out


def cited(body: str) -> list[str]:
    names = set(_CITE.findall(body)) | set(_CITE_BARE.findall(body))
    return sorted(n for n in names if (RESULTS / f"{n}.json").exists())


@cache
def thesis_values() -> tuple[float, ...]:
    """The thesis's own numbers that no results file records (``docs/thesis_values.json``)."""
    out: list[float] = []
    _leaves(json.loads(THESIS.read_text()), out)
    return tuple(sorted({abs(v) for v in out}))


def _check(body: str, files: list[str], heading: str, bad: list) -> None:
    values = tuple(sorted({v for f in files for v in file_values(f)} | set(thesis_values())))
    prose = strip(body)
    for m in _NUMBER.finditer(prose):
        tok = m.group()
        if "." not in tok and "e" not in tok and abs(_parse(tok)) <= 10:
            continue
        unit = _UNIT.match(prose, m.end())
        if not matches(tok, values, UNITS[unit.group(1)] if unit else (1.0,)):
            bad.append((heading, tok, files))


def unbacked(text: str) -> list[tuple[str, str, list[str]]]:
    """(section heading, number, cited files) for every number of the page that no cited file holds.

    A paragraph (or table row) that cites files of its own is checked against those only; the rest of a
    section against every file the section cites."""
    bad: list = []
    for heading, body in sections(text):
        rest = []
        for para in re.split(r"\n\s*\n", body):
            lines = para.splitlines()
            if lines and all(line.lstrip().startswith("|") for line in lines):  # a table: row by row
                for line in lines:
                    if cited(line):
                        _check(line, cited(line), heading, bad)
                    else:
                        rest.append(line)
            elif cited(para):
                _check(para, cited(para), heading, bad)
            else:
                rest.append(para)
        _check("\n\n".join(rest), cited(body), heading, bad)
    return bad


if __name__ == "__main__":
    status = 0
    for page in sys.argv[1:]:
        for heading, tok, files in unbacked(Path(page).read_text()):
            print(f"{page}: {heading[:60]!r}: {tok} (cited: {', '.join(files) or 'none'})")
            status = 1
    sys.exit(status)
