"""Command-line tool ``lfd-active`` (active learning over contexts, Section 7.4); ``lfd-train`` is in
:mod:`anticipatory.lfd.train_cli`.

``lfd-active`` keeps a session in a folder::

    lfd-active demo DIR [--dims 2] [--iterations 10]   # the main job: pouring database, no physics,
                                                       # ends with DIR/learning_curve.png + DIR/uncertainty.png
    lfd-active tasks                                   # the installed tasks (entry-point group anticipatory.tasks)
    lfd-active init DIR --task NAME [--task-arg KEY=VALUE ...] [--seed N] [--strategy ours]
                        [--search grid|tpe] [--n-init 2] [--manual] [--force]
    lfd-active query DIR [--template FILE.npz] [--png PATH | --no-png]
                                    # next context + what to record there; uncertainty plot (Fig. 7.11)
    lfd-active add DIR --demo FILE.npz [--context V ...] [--resample] [--allow-duplicate]
    lfd-active run DIR --iterations N   # automatic loop with the task's demonstrator until N requests
    lfd-active status DIR [--png PATH | --no-png]      # history table + entropy/cost curves

Tasks are resolved by :mod:`anticipatory.lfd.tasks`: an installed ``anticipatory.tasks`` entry point (``tasks``
lists them) or an import path ``MODULE:CLASS`` given with ``--trust MODULE:CLASS`` on every
command. A session folder never makes the CLI import anything else (docs/security.md). The
constructor gets the ``--task-arg`` values (JSON when they parse, else strings).

Demonstration files (``add``, ``query --template``) follow the one schema of ``data/README.md``
(:func:`anticipatory.lfd.io.load_demonstrations`): ``trajectories`` (T, D) or (N, T, D), ``contexts`` (D_s,) or
(N, D_s), optional ``dt``, ``dim_names``, ``context_names``, ``lengths``. ``--manual`` skips the
task's automatic initial demonstrations (add at least two yourself before ``query``).

Session files, all written atomically (temporary file, fsync, rename, the umask's permissions):
``state.npz`` (demonstrations, history, loop settings, random-generator state, task name, arguments
and fingerprint: the commit point), ``session.json`` (a readable copy of the task name and arguments,
written after the commit), ``model.pt`` (state dicts of the last fitted ProMP and BGMM, with the
``state_sha256`` of the state it belongs to, renamed into place after the commit). Every
read-modify-write holds the folder's advisory lock ``.lock`` and re-reads the state under it, so
concurrent ``add``/``run`` never lose a demonstration; ``run`` re-reads and continues when another
writer committed meanwhile. Killing any command at any moment leaves the last committed state;
running ``run`` again continues from it with the same result as an uninterrupted run.

Every error (bad files or arguments, a corrupt or foreign session, an untrusted task, a full or
read-only disk) prints one line ``error: ...`` on stderr and exits with status 2; nothing is
written by the failing command (``run`` keeps the demonstrations it committed before the error).
``query`` and ``status`` only read the session: on a read-only folder they print a note instead of
the figure (or write it where ``--png`` says).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import io
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from anticipatory.lfd.console import quiet_stdout, safe_streams

__all__ = ["main_active", "main", "CLIError"]

_SESSION = "session.json"
_STATE = "state.npz"
_MAX_RETRIES = 100


class CLIError(ValueError):
    """A user error: printed as ``error: ...``, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """argparse whose usage errors are CLIErrors (one ``error:`` line, exit 2)."""

    def error(self, message: str):  # type: ignore[override]
        raise CLIError(f"{self.prog}: {message}")


def _parse_task_args(items: Sequence[str] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for it in items or []:
        if "=" not in it:
            raise CLIError(f"--task-arg expects KEY=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        try:
            val = json.loads(v)
        except json.JSONDecodeError:
            val = v
        if isinstance(val, float) and not math.isfinite(val):
            raise CLIError(f"--task-arg {k}: non-finite numbers are not allowed")
        out[k] = val
    return out


# ------------------------------------------------------------------------------ session access
def _read_session_json(directory: Path) -> dict | None:
    path = directory / _SESSION
    if not path.exists():
        return None
    try:
        spec = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CLIError(f"{path} is not valid JSON: {exc}") from exc
    if not isinstance(spec, dict) or not isinstance(spec.get("task"), str) \
            or not isinstance(spec.get("task_kwargs", {}), dict):
        raise CLIError(f"{path} must be an object with 'task' (a string) and 'task_kwargs' (an object)")
    return {"task": spec["task"], "task_kwargs": spec.get("task_kwargs", {})}


def _same(a: dict | None, b: dict | None) -> bool:
    return a is not None and b is not None and a.get("task") == b.get("task") \
        and a.get("task_kwargs", {}) == b.get("task_kwargs", {})


def _open(directory: Path, trust: Sequence[str]):
    """Read the session in ``directory``: parse files (no code runs), resolve the task, load."""
    from anticipatory.lfd.context_active import ActiveLearningSession, read_state
    from anticipatory.lfd.tasks import make_task, strip_display_kwargs

    if not directory.is_dir() or not (directory / _STATE).exists():
        hint = " (an older session? re-run `lfd-active init`)" if (directory / _SESSION).exists() else ""
        raise CLIError(f"{directory} is not an lfd-active session (no {_STATE}){hint}; run `lfd-active init` first")
    st = read_state(directory)
    mirror = _read_session_json(directory)
    spec = st.meta.get("task")
    if not isinstance(spec, dict):  # a version-1 state: the task lived in session.json only
        if mirror is None:
            raise CLIError(f"{directory} has neither a task in {_STATE} nor a {_SESSION}")
        spec = mirror
    elif mirror is not None and not _same(mirror, spec) and not _same(mirror, spec.get("replaces")):
        raise CLIError(f"{directory / _SESSION} names task {mirror['task']} {mirror['task_kwargs']} but {_STATE} "
                       f"was recorded under {spec.get('task')} {spec.get('task_kwargs')}; the folder mixes two "
                       f"sessions (restore the matching file or re-run `lfd-active init --force`)")
    if not isinstance(spec.get("task"), str) or not isinstance(spec.get("task_kwargs", {}), dict):
        raise CLIError(f"{directory / _STATE} holds a malformed task description")
    # Folder data never turns on a window (a received state saying gui: true would open an X
    # display and hang a read-only `status`): such arguments are dropped before anything is built.
    name, task = make_task(spec["task"], strip_display_kwargs(spec.get("task_kwargs", {})), trust)
    sess = ActiveLearningSession.load(task, directory, st)
    return sess, {"task": name, "task_kwargs": spec.get("task_kwargs", {})}


def _write_mirror(directory: Path, spec: dict) -> None:
    """``session.json``, the readable copy of the task spec (after the commit; under the lock)."""
    from anticipatory.lfd.io import atomic_write_json

    if not _same(_read_session_json_quiet(directory), spec):
        atomic_write_json(directory / _SESSION, {"task": spec["task"], "task_kwargs": spec.get("task_kwargs", {}),
                                                 "version": 2, "note": "a copy; state.npz is authoritative"})


def _read_session_json_quiet(directory: Path) -> dict | None:
    try:
        return _read_session_json(directory)
    except CLIError:
        return None


@contextlib.contextmanager
def _lock(directory: Path):
    """The folder's advisory lock; once held, what killed writers left (``.state.npz.*.tmp`` ...) goes."""
    from anticipatory.lfd.io import clean_stale_temps, directory_lock

    with directory_lock(directory, timeout=float(os.environ.get("LFD_LOCK_TIMEOUT", "600"))):
        clean_stale_temps(directory, (_STATE, "model.pt", _SESSION))
        yield


_ACTIVE = ".active.lock"
_HELD_ACTIVE: dict[str, Any] = {}


@contextlib.contextmanager
def _active(directory: Path):
    """Mark ``directory`` as used by this process for the whole command (``DIR/.active.lock``, held
    if free, never waited for): commits still go through :func:`_lock`; this only lets another
    process tell that the session is in use before it advises ``--force``."""
    from filelock import FileLock, Timeout

    key = str(directory.resolve())
    lock = None
    if key not in _HELD_ACTIVE and directory.is_dir():
        cand = FileLock(os.path.join(key, _ACTIVE), thread_local=False)
        try:
            cand.acquire(timeout=0)
            lock = cand
            _HELD_ACTIVE[key] = cand
        except (Timeout, OSError):  # in use by another process, or a read-only folder
            lock = None
    try:
        yield
    finally:
        if lock is not None:
            _HELD_ACTIVE.pop(key, None)
            lock.release()


def _in_use(directory: Path) -> bool:
    """Whether another process holds ``DIR/.active.lock`` (see :func:`_active`)."""
    from filelock import FileLock, Timeout

    key = str(directory.resolve())
    if key in _HELD_ACTIVE or not (directory / _ACTIVE).exists():
        return False
    probe = FileLock(os.path.join(key, _ACTIVE), thread_local=False)
    try:
        probe.acquire(timeout=0)
    except Timeout:
        return True
    except OSError:
        return False
    probe.release()
    return False


def _force_hint(directory: Path, what: str = "overwrite") -> str:
    """The ``--force`` advice, never given while another process uses the session."""
    if _in_use(directory):
        return ("; it is in use by another lfd-active process right now: wait for that one to finish "
                "(--force would replace the session it is writing)")
    return f" (use --force to {what})"


def _or_force(directory: Path, what: str) -> str:
    if _in_use(directory):
        return (" (it is in use by another lfd-active process right now: wait for that one to finish; "
                "--force would replace the session it is writing)")
    return f", or --force to {what}"


class _Exists(CLIError):
    """The folder already holds a session (raised by :func:`_commit_new`)."""


# ------------------------------------------------------------------------------ figures
def _png_bytes(fig) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _entropy_model(sess, model):
    from anticipatory.lfd.context_active import BGMMContextModel

    if isinstance(model, BGMMContextModel):
        return model
    make = getattr(sess, "_make", None)
    m = make("ours") if callable(make) else BGMMContextModel()
    return m.fit(sess.contexts, sess.trajectories, seed=sess._fit_seed())


def _plot_query(sess, model, s_next: np.ndarray) -> bytes:
    """The epistemic entropy over the context space (1D curve / 2D heatmap, Fig. 7.11)."""
    plt = _pyplot()
    from matplotlib.patches import Ellipse

    space = sess.task.context_space
    ent_model = _entropy_model(sess, model)
    fig, ax = plt.subplots(figsize=(5, 4))
    if space.dim == 1:
        g = space.grid(200)
        ax.plot(g[:, 0], ent_model.score(g), color="C0", label="epistemic entropy")
        ax.scatter(sess.contexts[:, 0], ent_model.score(sess.contexts), marker="*", s=90, color="grey",
                   label="demonstrations", zorder=3)
        ax.axvline(s_next[0], color="red", label="next context")
        ax.set_xlabel(f"{space.names[0]} (context units)")
        ax.set_ylabel("epistemic entropy, lower bound (nats)")
    else:
        n = 40
        g = space.grid(n)
        H = ent_model.score(g).reshape(n, n)
        lo, hi = space.bounds[:, 0], space.bounds[:, 1]
        im = ax.imshow(H.T, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]), aspect="auto", cmap="viridis")
        fig.colorbar(im, ax=ax, label="epistemic entropy, lower bound (nats)")
        ax.scatter(sess.contexts[:, 0], sess.contexts[:, 1], marker="*", s=120, color="grey", edgecolor="black",
                   label="demonstrations", zorder=3)
        ax.scatter([s_next[0]], [s_next[1]], marker="*", s=200, color="red", edgecolor="black",
                   label="next context", zorder=4)
        # Context marginal of each BGMM component (1-sigma ellipses), as in Fig. 7.11.
        bg = ent_model.bgmm
        w = bg.weights.detach().numpy()
        _, loc, scale, df = (t.detach().numpy() for t in bg.predictive_params())
        for k in range(loc.shape[0]):
            C = scale[k, :2, :2] * (df[k] / (df[k] - 2) if df[k] > 2 else 1.0)
            vals, vecs = np.linalg.eigh(C)
            ang = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
            ax.add_patch(Ellipse(loc[k, :2], 2 * np.sqrt(max(vals[1], 0)), 2 * np.sqrt(max(vals[0], 0)), angle=ang,
                                 fill=False, edgecolor="white", lw=0.5 + 2 * float(w[k]), zorder=2,
                                 label="BGMM components (1σ)" if k == 0 else None))
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_xlabel(f"{space.names[0]} (context units)")
        ax.set_ylabel(f"{space.names[1]} (context units)")
    ax.legend(loc="best", fontsize=7)
    ax.set_title(f"{sess.n_demos} demonstrations")
    return _png_bytes(fig)


def _plot_curves(sess) -> bytes:
    """The learning curve: mean epistemic entropy and the task cost / held-out error."""
    plt = _pyplot()
    from anticipatory.lfd.context_active import curves

    cost_units = getattr(sess.task, "cost_units", "task units")
    panels = [("mean_entropy", "mean epistemic entropy (nats)"), ("cost", f"mean task cost ({cost_units})"),
              ("traj_error", "held-out trajectory RMS error (task units)")]
    panels = [p for p in panels if curves(sess.history, p[0])[0].size]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.2), squeeze=False)
    for ax, (key, label) in zip(axes[0], panels):
        x, y = curves(sess.history, key)
        ax.plot(x, y, "o-", label=f"strategy {sess.config.strategy}")
        ax.set_xlabel("requested demonstrations")
        ax.set_ylabel(label)
        ax.legend(fontsize=7)
    fig.suptitle(f"{sess.n_demos} demonstrations, strategy {sess.config.strategy}")
    return _png_bytes(fig)


def _read_only(exc: OSError) -> bool:
    return isinstance(exc, PermissionError) or exc.errno in (errno.EROFS, errno.EACCES, errno.EPERM)


def _emit_png(data: bytes, directory: Path, default_name: str, png: str | None, no_png: bool, label: str) -> None:
    """Write a figure to ``--png`` or into the session folder; a read-only folder only gets a note."""
    from anticipatory.lfd.io import atomic_write_bytes

    if no_png:
        return
    if png is not None:
        target = Path(png)
        if target.is_dir():
            raise CLIError(f"--png {target} is a directory; give a file path")
        atomic_write_bytes(target, data)
        print(f"{label}: {target}")
        return
    target = directory / default_name
    try:
        atomic_write_bytes(target, data)
    except OSError as exc:
        if not _read_only(exc):
            raise
        print(f"note: {directory} is read-only; no figure written (use --png PATH)", file=sys.stderr)
        return
    print(f"{label}: {target}")


# ------------------------------------------------------------------------------ subcommands
def _build(task_name: str, kwargs: dict, args, trust):
    """A complete new session in memory (initial demonstrations taken, model fitted, evaluated)."""
    from anticipatory.lfd.context_active import ActiveLearningSession, LoopConfig
    from anticipatory.lfd.tasks import make_task

    name, task = make_task(task_name, kwargs, trust)
    try:
        cfg = LoopConfig(strategy=args.strategy, n_init=args.n_init, search=args.search, seed=args.seed,
                         eval_at=() if args.no_cost else None, tpe_evals=args.tpe_evals)
    except (TypeError, ValueError) as exc:
        raise CLIError(str(exc)) from exc
    spec = {"task": name, "task_kwargs": kwargs}
    try:
        sess = ActiveLearningSession.create(task, cfg, None, initial=not args.manual, task_spec=dict(spec))
    except (ValueError, RuntimeError, ArithmeticError) as exc:
        raise CLIError(f"the task's initial demonstrations failed: {type(exc).__name__}: {exc}") from exc
    return sess, spec


def _commit_new(sess, spec: dict, directory: Path, force: bool) -> None:
    """Commit a session built by :func:`_build` into ``directory`` (atomic even over an old one)."""
    directory.mkdir(parents=True, exist_ok=True)
    with _lock(directory):
        exists = (directory / _STATE).exists()
        if exists and not force:
            raise _Exists(f"{directory} already holds a session{_force_hint(directory)}")
        old = _read_session_json_quiet(directory) if exists else None
        if old is not None and not _same(old, spec):
            sess.task_spec = {**spec, "replaces": old}  # session.json may lag behind if we are killed now
        sess.directory = directory
        sess.save(replace=True)
        _write_mirror(directory, spec)


def _cmd_init(args) -> int:
    directory = Path(args.dir)
    if directory.exists() and not directory.is_dir():
        raise CLIError(f"{directory} exists and is not a folder")
    if (directory / _STATE).exists() and not args.force:
        raise CLIError(f"{directory} already holds a session{_force_hint(directory)}")
    sess, spec = _build(args.task, _parse_task_args(args.task_arg), args, args.trust)
    with _new_folder(directory):
        _commit_new(sess, spec, directory, args.force)
    print(f"initialised {directory}: task {spec['task']}, {sess.n_demos} demonstrations, "
          f"strategy {sess.config.strategy}")
    return 0


@contextlib.contextmanager
def _new_folder(directory: Path):
    """Create ``directory`` if needed and hold :func:`_active` on it; a folder this command created
    is removed again if the command fails before anything is committed in it."""
    created = not directory.exists()
    directory.mkdir(parents=True, exist_ok=True)
    try:
        with _active(directory):
            yield
    except BaseException:
        if created and not (directory / _STATE).exists():
            for leftover in (_ACTIVE, ".lock"):
                with contextlib.suppress(OSError):
                    (directory / leftover).unlink()
            with contextlib.suppress(OSError):
                directory.rmdir()
        raise


def _need_two(sess) -> None:
    if sess.n_demos < 2:
        raise CLIError(f"the session has {sess.n_demos} demonstration(s); add at least 2 before querying")


def _fit(sess):
    try:
        return sess.fit()
    except (ValueError, RuntimeError, ArithmeticError) as exc:
        raise CLIError(f"cannot fit the model to the demonstrations: {type(exc).__name__}: {exc}") from exc


def _cmd_query(args) -> int:
    directory = Path(args.dir)
    sess, _ = _open(directory, args.trust)
    _need_two(sess)
    model = _fit(sess)
    try:
        s, score = sess.query(model)
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    from anticipatory.lfd.io import dumps_json, save_demonstrations

    task = sess.task
    T, D = (int(v) for v in task.trajectory_shape)
    dim_names = getattr(task, "dim_names", None)
    dt = getattr(task, "dt", None)
    demonstrate: dict[str, Any] = {"trajectories": [T, D]}
    # only what the task says: no invented names ("y0") and no "dt": null for a task that has none
    for key, val in (("dim_names", None if dim_names is None else list(dim_names)), ("dt", dt),
                     ("units", getattr(task, "units", None))):
        if val is not None:
            demonstrate[key] = val
    demonstrate["file"] = "an .npz with 'trajectories' (T, D) and 'contexts' (D_s,), see data/README.md"
    info = {"context": dict(zip(task.context_space.names, map(float, s))), "score": score,
            "strategy": sess.config.strategy, "n_demos": sess.n_demos, "demonstrate": demonstrate}
    if args.template is not None:
        tpl = Path(args.template)
        if tpl.is_dir():
            raise CLIError(f"--template {tpl} is a directory; give a file path")
        save_demonstrations(tpl, np.full((1, T, D), np.nan), s[None], dt=dt, dim_names=dim_names,
                            context_names=task.context_space.names)
        info["template"] = str(tpl)
    print(dumps_json(info))
    if task.context_space.dim <= 2 and not args.no_png:
        _emit_png(_plot_query(sess, model, s), directory, "query.png", args.png, args.no_png, "heatmap")
    return 0


def _cmd_add(args) -> int:
    from anticipatory.lfd.io import load_demonstrations, resample

    directory = Path(args.dir)
    paths = [Path(d) for d in args.demo]
    with _active(directory) if directory.is_dir() else _nolock(), _lock(directory) if directory.is_dir() else _nolock():
        sess, spec = _open(directory, args.trust)
        T, D = (int(v) for v in sess.task.trajectory_shape)
        batches = []
        for demo_path in paths:
            try:
                demos = load_demonstrations(demo_path, n_context=sess.task.context_space.dim)
            except (FileNotFoundError, ValueError) as exc:
                raise CLIError(str(exc)) from exc
            trajs, ctxs = demos.trajectories, demos.contexts
            if args.context is not None:
                if trajs.shape[0] != 1 or len(paths) != 1:
                    raise CLIError(f"--context applies to one demonstration; got {len(paths)} file(s), "
                                   f"{demo_path} holds {trajs.shape[0]}")
                ctxs = np.asarray(args.context, dtype=np.float64).reshape(1, -1)
                if ctxs.shape[1] != sess.task.context_space.dim:
                    raise CLIError(f"--context needs {sess.task.context_space.dim} numbers, got {ctxs.shape[1]}")
            if ctxs is None:
                raise CLIError(f"{demo_path}: no context: give --context or store 'contexts' in the file")
            if trajs.shape[1:] != (T, D):
                if args.resample and trajs.shape[2] == D:
                    trajs = np.stack([resample(tr, T) for tr in trajs])
                else:
                    hint = " (--resample interpolates it onto T samples)" if trajs.shape[2] == D else ""
                    raise CLIError(f"{demo_path}: trajectory must have shape {(T, D)}, got {trajs.shape[1:]}{hint}")
            batches.append((demo_path, ctxs, trajs))
        for demo_path, ctxs, trajs in batches:
            for i, (s, tr) in enumerate(zip(ctxs, trajs)):
                dup = sess.find_duplicate(s, tr)
                if dup is not None and not args.allow_duplicate:
                    repaired = _repair_model(_open(directory, args.trust)[0], directory)
                    note = " (its model.pt, stale after an interrupted commit, was refitted)" if repaired else ""
                    raise CLIError(f"{demo_path}: demonstration {i + 1} is already in the session (demonstration "
                                   f"{dup + 1}, from {sess.sources[dup]}){note}; --allow-duplicate adds it again")
                try:
                    sess.add_demonstration(s, tr, source=str(demo_path))
                except ValueError as exc:
                    raise CLIError(f"{demo_path}: {exc}") from exc
        all_ctx = np.concatenate([c for _, c, _ in batches], 0)
        if sess.n_demos >= 2:
            model = _fit(sess)
            names = ", ".join(str(p) for p in paths)
            try:
                rec = sess.evaluate(model, with_cost=False)
            except (ValueError, RuntimeError, ArithmeticError) as exc:
                raise CLIError(f"cannot evaluate the model with {names}: {type(exc).__name__}: {exc}") from exc
            if not all(math.isfinite(v) for v in rec.values() if isinstance(v, float)):
                raise CLIError(f"{names}: the model fitted with these demonstrations is not finite "
                               f"(values too large? {rec})")
            # a manual demonstration was not queried: its context is recorded as such, not as a query
            rec.update(query=None, context=all_ctx[-1].tolist(), score=None, source="manual")
            sess.history.append(rec)
        sess.save()
        _write_mirror(directory, spec)
    n = all_ctx.shape[0]
    first = sess.n_demos - n + 1
    which = f"demonstration {sess.n_demos}" if n == 1 else f"demonstrations {first}-{sess.n_demos}"
    print(f"added {which} at context {all_ctx.tolist() if n > 1 else all_ctx[0].tolist()}")
    return 0


def _repair_model(sess, directory: Path) -> bool:
    """Write ``model.pt`` for the committed state when the one on disk is stale (a kill between the
    rename of ``state.npz`` and that of ``model.pt``); ``True`` if it was rewritten."""
    import hashlib

    import torch

    from anticipatory.lfd.context_active import BGMMContextModel
    from anticipatory.lfd.io import atomic_write_bytes

    if sess.n_demos < 2 or sess.config.strategy not in ("ours", "random") or sess.saved_model_state() is not None:
        return False
    model = _fit(sess)  # sess must hold exactly the committed state (freshly opened)
    if not isinstance(model, BGMMContextModel) or model.promp is None:
        return False
    buf = io.BytesIO()
    torch.save({"n_demos": int(sess.n_demos), "state_sha256": sess._base_digest, **model.state_dict()}, buf)
    with _lock(directory):
        on_disk = hashlib.sha256((directory / _STATE).read_bytes()).hexdigest()
        if on_disk != sess._base_digest:  # another writer committed meanwhile: its save writes the model
            return False
        atomic_write_bytes(directory / "model.pt", buf.getvalue())
    return True


class _nolock:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _check_iterations(sess, n: int) -> None:
    if n < 0:
        raise CLIError(f"--iterations must be >= 0, got {n}")
    if 0 < sess.n_demos < 2:
        raise CLIError("the session has 1 demonstration; add another or re-init")
    space = sess.task.context_space
    if space.candidates is not None:
        free = int((~sess._asked(space.candidates)).sum())
        todo = max(0, n - sess.n_requested) + (sess.config.n_init if sess.n_demos == 0 else 0)
        if todo > free:
            most = sess.n_requested + free - (sess.config.n_init if sess.n_demos == 0 else 0)
            raise CLIError(f"the task has {space.candidates.shape[0]} candidate contexts and {free} are left: "
                           f"--iterations can be at most {most}")


def _committed_requests(directory: Path) -> int | None:
    """Requested demonstrations in the committed ``state.npz`` (``None`` if unreadable)."""
    from anticipatory.lfd.context_active import read_state

    try:
        st = read_state(directory)
        return max(int(st.contexts.shape[0]) - int(st.meta["config"].get("n_init", 2)), 0)
    except Exception:
        return None


def _run(directory: Path, n: int, trust, progress: bool):
    from anticipatory.lfd.context_active import SessionConflict

    noted = False
    for _ in range(_MAX_RETRIES):
        sess, spec = _open(directory, trust)
        _check_iterations(sess, n)
        if n < sess.n_requested and not noted:
            print(f"note: {directory} already has {sess.n_requested} requested demonstrations, more than "
                  f"--iterations {n}; nothing to run (demonstrations are never removed)", file=sys.stderr)
            noted = True
        try:
            sess.run(n, progress=progress)
            with _lock(directory):  # repair a session.json left behind by a killed `init --force`
                _write_mirror(directory, spec)
            _repair_model(_open(directory, trust)[0], directory)  # a model.pt left stale by a kill
            return sess, spec
        except SessionConflict:
            continue  # another writer committed: re-read its state and continue from there
        except (ValueError, RuntimeError, ArithmeticError) as exc:
            done = _committed_requests(directory)
            raise CLIError(f"run stopped after {done if done is not None else '?'} requested demonstrations "
                           f"(those are saved): {type(exc).__name__}: {exc}") from exc
        except OSError as exc:  # a full or read-only disk: say what *was* committed
            done = _committed_requests(directory)
            where = f" {exc.filename}" if getattr(exc, "filename", None) else ""
            why = "no space left on the device" if exc.errno == errno.ENOSPC else (exc.strerror or str(exc))
            raise CLIError(f"{why} while writing{where}; run stopped with {done if done is not None else '?'} "
                           f"requested demonstrations committed (the last uncommitted one is lost; run again "
                           f"to continue)") from exc
    raise CLIError(f"{directory} kept changing under the run ({_MAX_RETRIES} retries)")


def _cmd_run(args) -> int:
    directory = Path(args.dir)
    with _active(directory) if directory.is_dir() else _nolock():
        sess, _ = _run(directory, args.iterations, args.trust, not args.no_progress)
    last = sess.history[-1] if sess.history else {}
    ent = last.get("mean_entropy")
    print(f"{sess.n_requested} requested demonstrations; mean epistemic entropy "
          f"{'-' if ent is None else f'{ent:.3f}'}")
    return 0


def _print_table(sess, spec) -> None:
    print(f"task {spec['task']}  strategy {sess.config.strategy}  demonstrations {sess.n_demos}")
    print(f"{'n_demos':>7} {'requested':>9} {'query':>24} {'score':>10} {'entropy':>10} {'cost':>8}")
    for h in sess.history:
        # only queried demonstrations have a query (a manual `add` recorded its context there before)
        queried = h.get("query") is not None and h.get("source") != "manual"
        q = ",".join(f"{v:.3f}" for v in h["query"]) if queried else "-"
        sc = "-" if h.get("score") is None else f"{h['score']:.3f}"
        co = "-" if h.get("cost") is None else f"{h['cost']:.2f}"
        en = "-" if h.get("mean_entropy") is None else f"{h['mean_entropy']:.3f}"
        print(f"{h.get('n_demos', '-'):>7} {h.get('n_requested', '-'):>9} {q:>24} {sc:>10} {en:>10} {co:>8}")


def _cmd_status(args) -> int:
    directory = Path(args.dir)
    sess, spec = _open(directory, args.trust)
    _print_table(sess, spec)
    _print_stopping(sess.history)
    if sess.history:
        _emit_png(_plot_curves(sess), directory, "status.png", args.png, args.no_png, "curves")
    return 0


def _print_stopping(history) -> None:
    """The stopping rule (:func:`anticipatory.lfd.context_active.stopping_point`, beyond the thesis)."""
    from anticipatory.lfd.context_active import stopping_point

    ratios = [h.get("epistemic_ratio_max") for h in history if h.get("epistemic_ratio_max") is not None]
    if not ratios:
        return
    at = stopping_point(history)
    if at is None:
        print(f"stopping rule: keep demonstrating (largest epistemic/aleatoric variance ratio {ratios[-1]:.2f}, "
              f"stop below 1 for 2 models)")
    else:
        print(f"stopping rule: more demonstrations are unlikely to help (epistemic below aleatoric variance "
              f"everywhere since {at} requested demonstrations; now {ratios[-1]:.2f})")


def _cmd_tasks(args) -> int:
    from anticipatory.lfd.tasks import GROUP, installed_tasks

    tasks = installed_tasks()
    print(f"installed '{GROUP}' entry points ({len(tasks)}):")
    for name, value in sorted(tasks.items()):
        print(f"  {name:<20} {value}")
    return 0


def _cmd_demo(args) -> int:
    """The main job: active learning on the committed pouring database, no physics."""
    directory = Path(args.dir)
    if directory.exists() and not directory.is_dir():
        raise CLIError(f"{directory} exists and is not a folder")
    with _new_folder(directory):
        return _demo(args, directory)


def _check_resume(sess, have: dict, spec: dict, args, directory: Path) -> None:
    """Options given on a resume must be the session's own (no silent switch of strategy or seed)."""
    if not _same(have, spec):
        raise CLIError(f"{directory} holds another session ({have['task']} {have['task_kwargs']}); use another "
                       f"folder{_or_force(directory, 'replace it')}")
    for opt, stored in (("strategy", sess.config.strategy), ("seed", sess.config.seed)):
        given = getattr(args, opt)
        if given is not None and given != stored:
            raise CLIError(f"{directory} holds a session with --{opt} {stored}; this command asks for --{opt} "
                           f"{given}. Resume without --{opt} (or with --{opt} {stored}), use another folder"
                           f"{_or_force(directory, 'start over')}")


def _demo(args, directory: Path) -> int:
    spec = {"task": "pouring-db", "task_kwargs": {"dims": args.dims}}
    if (directory / _STATE).exists() and not args.force:
        sess, have = _open(directory, args.trust)
        _check_resume(sess, have, spec, args, directory)
        print(f"resuming {directory}: {sess.n_demos} demonstrations")
    else:
        args.n_init, args.search, args.no_cost, args.tpe_evals, args.manual = 2, "grid", False, 60, False
        given = {"strategy": args.strategy, "seed": args.seed}
        args.strategy = "ours" if args.strategy is None else args.strategy
        args.seed = 0 if args.seed is None else args.seed
        sess, spec = _build(spec["task"], spec["task_kwargs"], args, args.trust)
        try:
            _commit_new(sess, spec, directory, args.force)
            print(f"initialised {directory}: task {spec['task']} (dims={args.dims}), {sess.n_demos} demonstrations")
        except _Exists:
            # Another `demo` initialised the folder while this one built its session: join it (the
            # same task and options) rather than fail, or say why not; never advise --force here.
            sess, have = _open(directory, args.trust)
            args.strategy, args.seed = given["strategy"], given["seed"]
            _check_resume(sess, have, spec, args, directory)
            print(f"resuming {directory} (initialised by another process meanwhile): {sess.n_demos} demonstrations")
    sess, _ = _run(directory, args.iterations, args.trust, not args.no_progress)
    model = _fit(sess)
    s, _score = sess.query(model)
    from anticipatory.lfd.io import atomic_write_bytes

    curve, heat = directory / "learning_curve.png", directory / "uncertainty.png"
    atomic_write_bytes(curve, _plot_curves(sess))
    atomic_write_bytes(heat, _plot_query(sess, model, s))
    last = sess.history[-1]
    err = last.get("traj_error")
    print(f"{sess.n_requested} requested demonstrations; mean epistemic entropy {last['mean_entropy']:.3f}"
          + ("" if err is None else f"; held-out trajectory error {err:.4f}"))
    print(f"learning curve: {curve}")
    print(f"uncertainty heatmap: {heat}")
    return 0


# ------------------------------------------------------------------------------ parser + dispatch
_STRATEGIES = ["ours", "random", "gp", "conkey19"]  # anticipatory.lfd.context_models.Strategy (checked in tests)


def _active_parser() -> argparse.ArgumentParser:
    trust_help = "allow this import path as a task (runs its code; see docs/security.md)"
    top = _Parser(add_help=False)
    top.add_argument("--trust", action="append", default=[], metavar="MODULE:CLASS", help=trust_help)
    common = _Parser(add_help=False)  # SUPPRESS: a subcommand's default must not reset a top-level --trust
    common.add_argument("--trust", action="append", default=argparse.SUPPRESS, metavar="MODULE:CLASS",
                        help=trust_help)
    p = _Parser(prog="lfd-active", description="Active learning of context-conditioned ProMPs "
                "(thesis Section 7.4).", parents=[top])
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    q = sub.add_parser("init", help="create a session", parents=[common])
    q.add_argument("dir", help="the session folder (created)")
    q.add_argument("--task", required=True, help="an installed task name (see `lfd-active tasks`) or a "
                   "--trust'ed MODULE:CLASS implementing anticipatory.lfd.context_active.Task")
    q.add_argument("--task-arg", action="append", metavar="KEY=VALUE",
                   help="task constructor argument (JSON value, else a string); repeatable")
    q.add_argument("--seed", type=int, default=0, help="seed of the initial contexts and the fits (default 0)")
    q.add_argument("--strategy", default="ours", choices=_STRATEGIES,
                   help="how the next context is chosen (default ours: max epistemic entropy)")
    q.add_argument("--search", default="grid", choices=["grid", "tpe"],
                   help="argmax over the task's candidates/a grid, or hyperopt's TPE in the box (default grid)")
    q.add_argument("--n-init", type=int, default=2, help="random initial demonstrations (>= 2, default 2)")
    q.add_argument("--tpe-evals", type=int, default=60, help="score evaluations per TPE search (default 60)")
    q.add_argument("--manual", action="store_true", help="no automatic initial demonstrations")
    q.add_argument("--no-cost", action="store_true", help="never execute the task to measure its cost")
    q.add_argument("--force", action="store_true", help="replace an existing session (atomically)")
    q.set_defaults(func=_cmd_init)
    q = sub.add_parser("query", help="print the next context to demonstrate and what to record", parents=[common])
    q.add_argument("dir", help="the session folder")
    q.add_argument("--template", default=None, metavar="FILE.npz",
                   help="write a demonstration file to fill in (NaN trajectory of the right shape, the context)")
    q.add_argument("--png", default=None, metavar="PATH", help="write the figure here instead of DIR/query.png")
    q.add_argument("--no-png", action="store_true", help="no figure")
    q.set_defaults(func=_cmd_query)
    q = sub.add_parser("add", help="add recorded demonstrations", parents=[common])
    q.add_argument("dir", help="the session folder")
    q.add_argument("--demo", required=True, nargs="+", metavar="FILE.npz",
                   help="one or more .npz with 'trajectories' (T, D) or (N, T, D) [and 'contexts' (D_s,) or "
                   "(N, D_s)], see data/README.md; all are added in one commit")
    q.add_argument("--context", type=float, nargs="+", default=None, metavar="V",
                   help="the D_s context values of a single demonstration (instead of the file's 'contexts')")
    q.add_argument("--resample", action="store_true", help="interpolate other lengths onto the task's T samples")
    q.add_argument("--allow-duplicate", action="store_true", help="add a demonstration already in the session")
    q.set_defaults(func=_cmd_add)
    q = sub.add_parser("run", help="automatic loop with the task's demonstrator", parents=[common])
    q.add_argument("dir", help="the session folder")
    q.add_argument("--iterations", type=int, required=True, help="total requested demonstrations to reach")
    q.add_argument("--no-progress", action="store_true", help="no progress bar")
    q.set_defaults(func=_cmd_run)
    q = sub.add_parser("status", help="history table and curves", parents=[common])
    q.add_argument("dir", help="the session folder")
    q.add_argument("--png", default=None, metavar="PATH", help="write the figure here instead of DIR/status.png")
    q.add_argument("--no-png", action="store_true", help="no figure")
    q.set_defaults(func=_cmd_status)
    q = sub.add_parser("tasks", help="list the installed tasks", parents=[common])
    q.set_defaults(func=_cmd_tasks)
    q = sub.add_parser("demo", help="the main job: active learning on the committed pouring database "
                       "(no physics), learning curve + uncertainty heatmap", parents=[common])
    q.add_argument("dir", help="the session folder (created, or resumed)")
    q.add_argument("--dims", type=int, default=2, choices=[1, 2], help="context dimensions of the database")
    q.add_argument("--iterations", type=int, default=10,
                   help="total requested demonstrations to reach (default 10; a resume continues to it)")
    q.add_argument("--strategy", default=None, choices=_STRATEGIES,
                   help="how the next context is chosen (new session: default ours; a resume keeps the "
                   "session's and refuses another)")
    q.add_argument("--seed", type=int, default=None, help="seed (new session: default 0; a resume keeps the session's)")
    q.add_argument("--force", action="store_true", help="replace another session in DIR")
    q.add_argument("--no-progress", action="store_true", help="no progress bar")
    q.set_defaults(func=_cmd_demo)
    return p


def _error_line(exc: BaseException) -> str:
    from anticipatory.lfd.context_active import SessionCorrupt
    from anticipatory.lfd.io import LockTimeout
    from anticipatory.lfd.tasks import TaskError, UntrustedTask

    if isinstance(exc, (CLIError, SessionCorrupt, TaskError, UntrustedTask, LockTimeout)):
        msg = str(exc)
    elif isinstance(exc, OSError):
        where = f" {exc.filename}" if getattr(exc, "filename", None) else ""
        if exc.errno == errno.ENOSPC:
            msg = f"no space left on the device while writing{where}; nothing was committed"
        elif _read_only(exc):
            msg = f"cannot write{where}: {exc.strerror or exc} (read-only session folder?); nothing was committed"
        else:
            msg = f"{type(exc).__name__}{where}: {exc.strerror or exc}"
    else:
        msg = f"{type(exc).__name__}: {exc}"
    return "error: " + " ".join(msg.split())  # one line






def _dispatch(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> int:
    safe_streams()
    try:
        args = parser.parse_args(argv)
        import warnings

        from sklearn.exceptions import ConvergenceWarning

        with np.errstate(over="ignore", invalid="ignore", divide="ignore", under="ignore"), \
                warnings.catch_warnings():
            # the context models' BGMM settings are pinned (Section 7.4.1, max_iter=100): a fit that
            # stops there is the thesis's behaviour, not something the user can act on
            warnings.simplefilter("ignore", ConvergenceWarning)
            code = int(args.func(args) or 0)  # overflow is reported by the finiteness checks
        sys.stdout.flush()  # a closed pipe shows up here, not in the interpreter's exit
        return code
    except SystemExit as exc:  # --help
        return int(exc.code or 0) if isinstance(exc.code, int) else 0
    except BrokenPipeError:
        quiet_stdout()
        return 0
    except KeyboardInterrupt:
        print("error: interrupted (the last committed state is kept)", file=sys.stderr)
        return 130
    except Exception as exc:  # every error path: one line, exit 2, nothing committed
        if os.environ.get("LFD_DEBUG"):
            raise
        print(_error_line(exc), file=sys.stderr)
        return 2


def main_active(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``lfd-active``; returns the exit status (the console script exits with it)."""
    code = _dispatch(_active_parser(), argv)
    if argv is None:
        sys.exit(code)
    return code


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m anticipatory.lfd.cli active|train ...``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in ("active", "train"):
        print("usage: python -m anticipatory.lfd.cli active|train ...", file=sys.stderr)
        return 2
    if argv[0] == "active":
        return main_active(argv[1:])
    from anticipatory.lfd.train_cli import main_train

    return main_train(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
