"""Small I/O helpers shared by the library and the experiments.

* :func:`atomic_write_bytes` / :func:`write_temp` + :func:`commit_temp`: a crash at any moment
  leaves either the old or the new file, never a torn one; files get the permissions the umask
  allows (like ``open``), not ``mkstemp``'s 0600; :func:`clean_stale_temps` removes what a killed
  writer left behind.
* :func:`dumps_json` / :func:`atomic_write_json`: strict JSON (non-finite floats become ``null``,
  never ``NaN``); :func:`to_jsonable` converts tensors and numpy values.
* :func:`directory_lock`: an advisory, per-folder, re-entrant file lock (``filelock``) for
  read-modify-write sequences on a session folder.
* :func:`load_demonstrations` / :func:`save_demonstrations`: the one demonstration file schema of
  ``data/README.md`` (used by ``lfd-active add``/``query --template``, ``lfd-train`` and the data
  scripts). :data:`DEMO_KEYS` lists its keys.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "atomic_write_bytes",
    "atomic_write_json",
    "write_temp",
    "commit_temp",
    "clean_stale_temps",
    "dumps_json",
    "to_jsonable",
    "directory_lock",
    "LockTimeout",
    "DEMO_KEYS",
    "Demonstrations",
    "load_demonstrations",
    "save_demonstrations",
    "resample",
    "not_npz_reason",
]


# ------------------------------------------------------------------------------ JSON
def to_jsonable(obj: Any) -> Any:
    """Convert tensors, numpy arrays and scalars (recursively) to plain JSON types.

    Non-finite floats become ``None`` so that the JSON stays standard.
    """
    try:
        import torch

        if isinstance(obj, torch.Tensor):
            obj = obj.detach().cpu().numpy()
    except ImportError:  # pragma: no cover - torch is a hard dependency
        pass
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def dumps_json(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`to_jsonable` ``(obj)`` that can never emit ``NaN``/``Infinity``."""
    return json.dumps(to_jsonable(obj), allow_nan=False, **kwargs)


# ------------------------------------------------------------------------------ atomic writes
_UMASK_LOCK = threading.Lock()


def _umask() -> int:
    with _UMASK_LOCK:  # os.umask can only be read by setting it
        old = os.umask(0o022)
        os.umask(old)
    return old


def _write_all(fd: int, data: bytes) -> None:
    """Write every byte of ``data`` to ``fd`` (the one place bytes hit the disk; tests patch it)."""
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def write_temp(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` into a new temporary file ``.NAME.*.tmp`` next to ``path`` (fsynced, mode
    ``0o666 & ~umask``) and return its path; :func:`commit_temp` renames it onto ``path``.

    On any error the temporary file is removed and the error re-raised (``path`` is untouched).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        try:
            os.fchmod(fd, 0o666 & ~_umask())
            _write_all(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return Path(tmp)


def commit_temp(tmp: str | os.PathLike, path: str | os.PathLike) -> None:
    """Atomically rename the temporary file ``tmp`` onto ``path`` and fsync the folder."""
    try:
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(Path(path).parent)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: a temporary file in the same folder, then rename."""
    commit_temp(write_temp(path, data), path)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    """Atomically write ``obj`` as strict JSON (indented, sorted keys)."""
    atomic_write_bytes(path, (dumps_json(obj, indent=2, sort_keys=True) + "\n").encode())


def clean_stale_temps(directory: str | os.PathLike, names: Sequence[str] | None = None,
                      min_age_s: float = 0.0) -> list[Path]:
    """Remove the ``.NAME.*.tmp`` files a killed :func:`write_temp` left in ``directory``.

    Only temporaries of the file names in ``names`` (all if ``None``) older than ``min_age_s``
    seconds are removed; call it while holding the folder's :func:`directory_lock` when every
    writer of those names holds it too. Returns the removed paths.
    """
    directory = Path(directory)
    removed = []
    now = time.time()
    for p in directory.glob(".*.tmp"):
        if names is not None and not any(p.name.startswith(f".{n}.") for n in names):
            continue
        try:
            if now - p.stat().st_mtime >= min_age_s:
                p.unlink()
                removed.append(p)
        except OSError:
            continue
    return removed


# ------------------------------------------------------------------------------ locking
class LockTimeout(TimeoutError):
    """Another process held the folder's lock for longer than the timeout."""


_LOCKS: dict[str, Any] = {}
_LOCKS_GUARD = threading.Lock()
LOCK_NAME = ".lock"


@contextlib.contextmanager
def directory_lock(directory: str | os.PathLike, timeout: float = 600.0) -> Iterator[None]:
    """Hold the advisory lock ``DIRECTORY/.lock`` (``filelock``, ``flock`` on POSIX).

    Re-entrant within a process (one lock object per folder, with a counter); waits at most
    ``timeout`` seconds for another process, then raises :class:`LockTimeout`. Creating the lock
    file needs write access: a read-only folder raises ``PermissionError``/``OSError``.
    """
    from filelock import FileLock, Timeout

    key = str(Path(directory).resolve())
    with _LOCKS_GUARD:
        lock = _LOCKS.get(key)
        if lock is None:
            lock = FileLock(os.path.join(key, LOCK_NAME), thread_local=False)
            _LOCKS[key] = lock
    try:
        lock.acquire(timeout=timeout)
    except Timeout as exc:
        raise LockTimeout(f"{directory} is locked by another process (waited {timeout:.0f} s)") from exc
    try:
        yield
    finally:
        lock.release()


# ------------------------------------------------------------------------------ demonstration files
#: key -> (shape, meaning) of the demonstration file schema (data/README.md documents the same table).
DEMO_KEYS: dict[str, tuple[str, str]] = {
    "trajectories": ("(N, T, D) or (T, D)", "N demonstrations of D-dimensional trajectories, T samples each"),
    "lengths": ("(N,)", "optional: valid samples of each demonstration (variable lengths, padded with NaN)"),
    "contexts": ("(N, D_s) or (D_s,)", "optional: context s of each demonstration"),
    "dt": ("()", "optional: sampling period in seconds"),
    "dim_names": ("(D,)", "optional: names of the trajectory dimensions"),
    "context_names": ("(D_s,)", "optional: names of the context dimensions"),
}
class _SchemaError(ValueError):
    """A schema violation found by :func:`load_demonstrations` (re-raised as is)."""


#: accepted older spellings (single demonstration files of earlier versions)
_ALIASES = {"trajectory": "trajectories", "context": "contexts"}


@dataclass(frozen=True)
class Demonstrations:
    """A demonstration file's content: ``trajectories (N, T, D)`` float64 (every one resampled to
    the common ``T`` when the file gives ``lengths``), ``contexts (N, D_s)`` or ``None``, and the
    optional metadata."""

    trajectories: np.ndarray
    contexts: np.ndarray | None = None
    dt: float | None = None
    dim_names: tuple[str, ...] | None = None
    context_names: tuple[str, ...] | None = None


def resample(trajectory: np.ndarray, T: int) -> np.ndarray:
    """Linear interpolation of ``trajectory (T_i, D)`` onto ``T`` evenly spaced phases in [0, 1]
    (the alignment of variable-length demonstrations, thesis Section 7.4.2)."""
    tr = np.asarray(trajectory, dtype=np.float64)
    if tr.ndim != 2 or tr.shape[0] < 2:
        raise ValueError(f"trajectory must be (T_i >= 2, D), got {tr.shape}")
    if int(T) < 2:
        raise ValueError(f"T must be >= 2, got {T}")
    z_old = np.linspace(0.0, 1.0, tr.shape[0])
    z_new = np.linspace(0.0, 1.0, int(T))
    return np.stack([np.interp(z_new, z_old, tr[:, d]) for d in range(tr.shape[1])], -1)


def _numeric(name: str, a: np.ndarray, path: Path) -> np.ndarray:
    if np.iscomplexobj(a):
        raise _SchemaError(f"{path}: {name!r} is complex ({a.dtype}); demonstrations must be real")
    if a.dtype == bool or not np.issubdtype(a.dtype, np.number):
        raise _SchemaError(f"{path}: {name!r} must be numeric, got dtype {a.dtype}")
    out = a.astype(np.float64)
    if not np.all(np.isfinite(out)):
        raise _SchemaError(f"{path}: {name!r} must be finite (no NaN/inf)")
    return out


def _names(z: Any, key: str, n: int, path: Path) -> tuple[str, ...] | None:
    if key not in z.files:
        return None
    a = np.asarray(z[key])
    if a.dtype.kind not in "US" or a.shape != (n,):
        raise _SchemaError(f"{path}: {key!r} must be {n} strings, got dtype {a.dtype} shape {a.shape}")
    return tuple(str(v) for v in a.tolist())


def not_npz_reason(path: str | os.PathLike) -> str | None:
    """Why ``path`` is not an ``.npz`` archive, judged from its first bytes (``None``: it may be one).

    ``np.load(allow_pickle=False)`` answers anything that is not a zip or ``.npy`` with "use
    allow_pickle=", which sends a user with a MATLAB file the wrong way."""
    try:
        with open(path, "rb") as f:
            head = f.read(128)
    except OSError:
        return None
    if head.startswith(b"PK"):
        return None
    if head.startswith(b"MATLAB") or head.startswith(b"\x89HDF") or Path(path).suffix.lower() == ".mat":
        kind = "a MATLAB .mat file"
        fix = ("convert it, e.g. d = scipy.io.loadmat(FILE); np.savez('demos.npz', trajectories=...) "
               "with an (N, T, D) array, see data/README.md")
    elif head.startswith(b"\x93NUMPY"):
        kind, fix = "a single .npy array", "save it as np.savez('demos.npz', trajectories=a)"
    elif head[:1] in (b"\x80",):
        kind, fix = "a Python pickle (never loaded)", "save the arrays with np.savez"
    elif not head:
        kind, fix = "empty", "write it again with np.savez"
    else:
        kind, fix = "not a zip archive", "save the arrays with np.savez (see data/README.md)"
    return f"{path} is not a readable .npz file ({kind}); {fix}"


def load_demonstrations(path: str | os.PathLike, *, n_context: int | None = None) -> Demonstrations:
    """Read and validate a demonstration file (schema: :data:`DEMO_KEYS`, data/README.md).

    Never unpickles (``allow_pickle=False``). ``n_context`` checks the context dimension. Raises
    ``FileNotFoundError`` for a missing file and ``ValueError`` naming the key for anything else
    (not an ``.npz``, truncated, missing/unknown key, complex, non-numeric, NaN, wrong shape).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"demonstration file {path} does not exist")
    reason = not_npz_reason(path)
    if reason is not None:
        raise _SchemaError(reason)
    try:
        with np.load(path, allow_pickle=False) as z:
            files = {_ALIASES.get(k, k): k for k in z.files}
            if "trajectories" not in files:
                raise _SchemaError(f"{path}: expected a key 'trajectories' (N, T, D) or (T, D), "
                                   f"found {sorted(z.files)}")
            # other keys are ignored (task-specific datasets add their own, e.g. the pouring databases)
            raw = {k: np.asarray(z[orig]) for k, orig in files.items() if k in DEMO_KEYS
                   and k not in ("dim_names", "context_names")}
            tr = _numeric("trajectories", raw["trajectories"], path) if "lengths" not in raw else None
            if tr is None:
                a = raw["trajectories"]
                if np.iscomplexobj(a) or a.dtype == bool or not np.issubdtype(a.dtype, np.number):
                    raise _SchemaError(f"{path}: 'trajectories' must be real numbers, got dtype {a.dtype}")
                tr = a.astype(np.float64)
            if tr.ndim == 2:
                tr = tr[None]
            if tr.ndim != 3 or tr.shape[0] < 1 or tr.shape[1] < 1 or tr.shape[2] < 1:
                raise _SchemaError(f"{path}: 'trajectories' must be (N, T, D) or (T, D), "
                                   f"got {raw['trajectories'].shape}")
            if "lengths" in raw:
                lengths = raw["lengths"]
                if lengths.dtype.kind not in "iu" or lengths.shape != (tr.shape[0],):
                    raise _SchemaError(f"{path}: 'lengths' must be {tr.shape[0]} integers, got {lengths.dtype} "
                                     f"{lengths.shape}")
                if np.any(lengths < 2) or np.any(lengths > tr.shape[1]):
                    raise _SchemaError(f"{path}: 'lengths' must be in [2, {tr.shape[1]}], got {lengths.tolist()}")
                rows = []
                for i, n in enumerate(lengths.tolist()):
                    valid = tr[i, :n]
                    if not np.all(np.isfinite(valid)):
                        raise _SchemaError(f"{path}: 'trajectories' must be finite within 'lengths' (demo {i})")
                    rows.append(resample(valid, tr.shape[1]))
                tr = np.stack(rows)
            ctx = None
            if "contexts" in raw:
                ctx = _numeric("contexts", raw["contexts"], path)
                if ctx.ndim <= 1:
                    ctx = ctx.reshape(1, -1)
                if ctx.ndim != 2 or ctx.shape[0] != tr.shape[0]:
                    raise _SchemaError(f"{path}: 'contexts' must be (N={tr.shape[0]}, D_s), "
                                       f"got {raw['contexts'].shape}")
                if n_context is not None and ctx.shape[1] != n_context:
                    raise _SchemaError(f"{path}: 'contexts' must hold {n_context} numbers per demonstration, "
                                     f"got shape {raw['contexts'].shape}")
            dt = None
            if "dt" in raw:
                d = _numeric("dt", raw["dt"], path)
                if d.shape not in ((), (1,)) or float(d.reshape(-1)[0]) <= 0:
                    raise _SchemaError(f"{path}: 'dt' must be one positive number, got {raw['dt']}")
                dt = float(d.reshape(-1)[0])
            dim_names = _names(z, "dim_names", tr.shape[2], path)
            ctx_names = _names(z, "context_names", ctx.shape[1], path) if ctx is not None else None
    except _SchemaError:
        raise
    except Exception as exc:  # not a zip, truncated, pickled objects, bad CRC ...
        raise _SchemaError(f"{path} is not a readable .npz demonstration file: {type(exc).__name__}: {exc}") from exc
    return Demonstrations(tr, ctx, dt, dim_names, ctx_names)


def save_demonstrations(path: str | os.PathLike, trajectories: np.ndarray, contexts: np.ndarray | None = None, *,
                        dt: float | None = None, dim_names: Sequence[str] | None = None,
                        context_names: Sequence[str] | None = None, lengths: Sequence[int] | None = None) -> None:
    """Atomically write a demonstration file in the schema :func:`load_demonstrations` reads.

    ``trajectories (N, T, D)`` (NaN allowed only as padding after ``lengths`` or in a template a
    teacher fills in), ``contexts (N, D_s)``.
    """
    tr = np.asarray(trajectories)
    if np.iscomplexobj(tr) or tr.ndim != 3:
        raise ValueError(f"trajectories must be a real (N, T, D) array, got {tr.dtype} {tr.shape}")
    arrays: dict[str, np.ndarray] = {"trajectories": tr.astype(np.float64)}
    if contexts is not None:
        c = np.asarray(contexts, dtype=np.float64)
        if c.ndim != 2 or c.shape[0] != tr.shape[0]:
            raise ValueError(f"contexts must be (N={tr.shape[0]}, D_s), got {c.shape}")
        arrays["contexts"] = c
    if lengths is not None:
        arrays["lengths"] = np.asarray(lengths, dtype=np.int64)
    if dt is not None:
        arrays["dt"] = np.asarray(float(dt))
    if dim_names is not None:
        arrays["dim_names"] = np.asarray([str(v) for v in dim_names])
    if context_names is not None:
        arrays["context_names"] = np.asarray([str(v) for v in context_names])
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())
