"""The documentation site builds strict, its tutorial code runs, and every number of its pages is backed.

- ``mkdocs build --strict`` (the `docs` extra, in `dev`): no broken link, image or cross-reference; the API
  pages hold every module of the three packages (griffe read the sources through the docs hook).
- The Python blocks of the tutorial pages run as written (the walk-through and the learning example have
  tests of their own with extra checks: tests/test_readme_walkthrough.py, tests/test_readme_learning.py).
- Every literal number of a page is found in a committed file that its section cites (``docs/numbers.py``);
  the generated tables read their files (``docs/tables.py``).
- Results hygiene (issue 24): no machine paths in ``docs/results``; every experiment of the thesis map has
  a committed result or says "not run"; variant figures are titled as variants.
"""

from __future__ import annotations

import contextlib
import html
import importlib.util
import io
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
RESULTS = DOCS / "results"
#: pages whose Python blocks run in a test file of their own
OWN_TESTS = {"walkthrough.md", "learning-through-controllers.md"}


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"_docs_{name}", DOCS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


numbers = _load("numbers")
tables = _load("tables")


def _pages() -> list[Path]:
    return sorted(DOCS.glob("*.md"))


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocstrings_handlers.python")
    out = tmp_path_factory.mktemp("site")
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-f", str(ROOT / "mkdocs.yml"),
                           "-d", str(out)], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    return out


def test_site_builds_strict_with_every_page_and_module(site):
    for page in _pages():
        name = page.stem
        assert (site / ("index.html" if name == "index" else f"{name}/index.html")).exists(), name
    hooks = _load("hooks")
    for pkg in hooks.PACKAGES:
        page = (site / "api" / pkg / "index.html").read_text()
        for mod in hooks.modules(pkg):
            assert f'id="{mod}"' in page, f"{mod} missing from the API page of anticipatory.{pkg}"
    # every link between pages was resolved by MkDocs (an included file's links too): none is left to a .md file
    for html_file in site.rglob("*.html"):
        left = re.findall(r'href="([^"#]+\.md)"', html_file.read_text())
        assert not left, (html_file.relative_to(site), left)
    # the macros were expanded (tables generated, the claims file included), none is left in a page
    ch7 = html.unescape((site / "chapter-7-active-learning" / "index.html").read_text())
    assert "{{" not in ch7 and "pouring_claims" in ch7
    claims = (RESULTS / "pouring_claims.md").read_text()
    text = re.sub(r"<[^>]+>", "", ch7)
    for tok in set(re.findall(r"\d+\.\d+", claims)):  # every measured value of the report is on the page
        assert tok in text, tok
    assert text.count("✓") >= claims.count("✓") and text.count("✗") >= claims.count("✗")


def _nav_pages(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    if isinstance(node, list):
        return [p for item in node for p in _nav_pages(item)]
    if isinstance(node, dict):
        return [p for v in node.values() for p in _nav_pages(v)]
    return []


def test_every_page_is_in_the_nav():
    yaml = pytest.importorskip("yaml")

    cfg = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    nav = set(_nav_pages(cfg["nav"]))
    pages = {p.name for p in _pages()}
    assert pages <= nav, pages - nav
    assert {"api/lfd.md", "api/control.md", "api/experiments.md"} <= nav


def _python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


TUTORIAL_BLOCKS = [(p.name, i, b) for p in _pages() if p.name not in OWN_TESTS
                   for i, b in enumerate(_python_blocks(p.read_text()))]


def test_tutorial_pages_have_their_blocks():
    assert {name for name, _, _ in TUTORIAL_BLOCKS} == {"getting-started.md"}
    for name in OWN_TESTS:
        assert len(_python_blocks((DOCS / name).read_text())) == 1, name


@pytest.mark.parametrize(("page", "index", "block"), TUTORIAL_BLOCKS, ids=lambda v: str(v)[:30])
def test_tutorial_block_runs(page, index, block, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with contextlib.redirect_stdout(io.StringIO()):
        exec(compile(block, f"docs/{page}[{index}]", "exec"), {})


def test_readme_quickstart_is_the_getting_started_quickstart():
    readme = _python_blocks((ROOT / "README.md").read_text())
    page = _python_blocks((DOCS / "getting-started.md").read_text())
    assert readme and page and readme[0] == page[0]


@pytest.mark.parametrize("page", [p.name for p in _pages()])
def test_every_number_of_a_page_is_in_a_cited_file(page):
    bad = numbers.unbacked((DOCS / page).read_text())
    assert not bad, "\n".join(f"{h[:50]!r}: {tok} not in {files or 'any cited file'}" for h, tok, files in bad)


def test_number_check_catches_a_number_no_file_holds():
    """The check can fail: a value changed in the page, an uncited file, a wrong unit are reported."""
    ok = "## S\n\nDS-DDP reaches 22 % of the targets (`docs/results/push_ddp.json`).\n"
    assert numbers.unbacked(ok) == []
    assert numbers.unbacked(ok.replace("22 %", "37 %"))  # no such value in the file
    assert numbers.unbacked(ok.replace("`docs/results/push_ddp.json`", "no file"))
    assert numbers.unbacked("## S\n\n244.0 ± 67.5 (`docs/results/push_ddp.json`)\n")  # sls_mug_sugar's numbers
    assert numbers.unbacked("## S\n\n244.0 ± 67.5 (`docs/results/sls_mug_sugar.json`)\n") == []
    # references and code are not results
    assert numbers.unbacked("## S\n\nEqs. 6.7–6.10 and (7.14), Table 3.3, `--seeds 37`.\n") == []


def test_generated_tables_read_the_files():
    d = json.loads((RESULTS / "push_ddp.json").read_text())
    table = tables.render("push_ddp")
    for m in d["config"]["methods"]:
        r = d["results"][m]
        assert f"{100 * r['success']:.0f} %" in table
        assert f"{r['x_cm'][0]:.2f}".replace("-", "−") in table
    for name in tables.TABLES:
        assert tables.render(name).startswith("| ")
    with pytest.raises(KeyError, match="no results table"):
        tables.render("nope")


# --- results hygiene (issue 24 item 4) -------------------------------------------------------------------

_MACHINE_PATH = re.compile(r"(?<![\w.])/(?:work|home|tmp|root|Users|mnt|scratch|private|var/folders)/[^\s\"']+")
#: regenerated by other work (the pouring studies); listed so that the test fails once they are clean
PENDING_PATHS = {"pouring_active_2d.json"}


def _committed_results() -> list[Path]:
    out = subprocess.run(["git", "ls-files", "docs/results"], capture_output=True, text=True, cwd=ROOT)
    if out.returncode != 0:
        pytest.skip("not a git checkout")
    return [ROOT / p for p in out.stdout.split() if p.endswith((".json", ".md", ".txt"))]


def test_no_machine_paths_in_committed_results():
    offenders = {p.name: _MACHINE_PATH.findall(p.read_text())[:3] for p in _committed_results()
                 if _MACHINE_PATH.search(p.read_text())}
    assert set(offenders) <= PENDING_PATHS, {k: v for k, v in offenders.items() if k not in PENDING_PATHS}
    # the pending list shrinks with the files: a file regenerated without machine paths must leave it
    assert PENDING_PATHS <= set(offenders), f"clean now, remove from PENDING_PATHS: {PENDING_PATHS - set(offenders)}"


def test_thesis_map_rows_have_a_result_or_say_not_run():
    rows = [r for r in (DOCS / "thesis-map.md").read_text().splitlines() if r.startswith("| ") and "---" not in r]
    assert len(rows) > 30
    for row in rows[1:]:
        cells = [c.strip() for c in row.strip().strip("|").split("|")]
        command, result = cells[2], cells[-1]
        if "python -m anticipatory.experiments" not in command:
            continue
        named = re.findall(r"`([\w*]+)\.(?:\{json,png\}|json|png|md)`", result)
        files = [f for n in named for ext in ("json", "md") for f in RESULTS.glob(f"{n}.{ext}")]
        files += [ROOT / p for p in re.findall(r"`([\w/]+\.npz)`", result) if (ROOT / p).exists()]
        assert files or "not run" in result, row
        if "not run" not in result:
            assert all(list(RESULTS.glob(f"{n}.*")) for n in named), row


def test_not_run_experiments_are_marked_on_their_chapter_pages():
    """The experiments with no committed result (issue 24) say so, with the reason, where the docs list them."""
    pages = {"impedance.adaptive_promp_2d": "chapter-6-pushing-impedance.md",
             "impedance.ball_in_box": "chapter-6-pushing-impedance.md",
             "ik.robust": "chapter-3-alspg.md", "ik.planar": "chapter-3-alspg.md",
             "alspg.panda_mpc": "chapter-3-alspg.md", "sls.robust": "chapter-4-5-sls-nullspace.md"}
    for module, page in pages.items():
        text = (DOCS / page).read_text()
        name = module.split(".")[1]
        assert not list(RESULTS.glob(f"{name}.json")) and not list(RESULTS.glob(f"*{name}.json")), module
        i = text.index(f"anticipatory.experiments.{module}")
        window = text[max(0, i - 400): i + 400]
        assert "not run" in window.lower() or "not been run" in window.lower(), module
        assert "no full run has been made" in window, module


def test_variant_figures_are_titled_as_variants():
    """A Table 6.1 run with other solver settings than the thesis's says so in its figure (issue 24)."""
    from anticipatory.experiments.pushing import ddp

    d = json.loads((RESULTS / "push_ddp_ilqr_defaults.json").read_text())
    methods = d["config"]["methods"]
    fig = ddp._figure(d["results"], methods, 2, d["config"]["solver"])
    title = fig.axes[0].get_title()
    assert "variant" in title and "armijo" in title
    main = ddp._figure(d["results"], methods, 2, dict(ddp.SOLVER))
    assert "variant" not in main.axes[0].get_title()
