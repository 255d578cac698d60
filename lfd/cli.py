"""Command-line tool ``lfd-active`` (active learning over contexts, Section 7.4); ``lfd-train`` is in
:mod:`lfd.train_cli`.

``lfd-active`` keeps a session in a folder::

    lfd-active init DIR --task MODULE:CLASS [--task-arg KEY=VALUE ...] [--seed N] [--strategy ours]
                        [--search grid|tpe] [--n-init 2] [--manual]
    lfd-active query DIR            # next context and its epistemic entropy (+ DIR/query.png, Fig. 7.11)
    lfd-active add DIR --demo FILE.npz [--context V ...]   # a demonstration a person recorded
    lfd-active run DIR --iterations N   # automatic loop with the task's demonstrator until N requests
    lfd-active status DIR           # history table + DIR/status.png (entropy and cost curves)

The task is any class implementing :class:`lfd.context_active.Task`, loaded by import path; its
constructor gets the ``--task-arg`` values (parsed as JSON when possible, else strings). A
demonstration file for ``add`` is an ``.npz`` with ``trajectory`` (T, D) and, unless ``--context``
is given, ``context`` (D_s,). ``--manual`` skips the task's automatic initial demonstrations (add at
least two yourself before ``query``).

Session files (all written atomically, temporary file then rename): ``session.json`` (task spec and
arguments), ``state.npz`` (demonstrations, history, loop settings, random-generator state: the commit
point), ``model.pt`` (state dicts of the last fitted ProMP and BGMM). Killing ``run`` at any moment
and running it again continues from the last completed demonstration with the same result as an
uninterrupted run.

Errors in the input (bad files, bad arguments) print ``error: ...`` and exit with status 2 without
changing the session.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["main_active", "main"]

_SESSION = "session.json"


class CLIError(ValueError):
    """A user error: printed as ``error: ...``, exit status 2."""


def _parse_task_args(items: Sequence[str] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for it in items or []:
        if "=" not in it:
            raise CLIError(f"--task-arg expects KEY=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def _load_session(directory: Path):
    from experiments.sweep import load_task  # the CLI is allowed to load tasks by import path
    from lfd.context_active import ActiveLearningSession

    spec_path = directory / _SESSION
    if not spec_path.exists():
        raise CLIError(f"{directory} is not an lfd-active session (no {_SESSION}); run `lfd-active init` first")
    spec = json.loads(spec_path.read_text())
    task = load_task(spec["task"], spec.get("task_kwargs", {}))
    if not (directory / "state.npz").exists():
        raise CLIError(f"{directory} has no state.npz; re-run `lfd-active init`")
    return ActiveLearningSession.load(task, directory), spec


# ------------------------------------------------------------------------------ subcommands
def _cmd_init(args) -> int:
    from experiments.common import atomic_write_json
    from experiments.sweep import load_task
    from lfd.context_active import ActiveLearningSession, LoopConfig

    directory = Path(args.dir)
    if (directory / "state.npz").exists() and not args.force:
        raise CLIError(f"{directory} already holds a session (use --force to overwrite)")
    kwargs = _parse_task_args(args.task_arg)
    try:
        task = load_task(args.task, kwargs)
        cfg = LoopConfig(strategy=args.strategy, n_init=args.n_init, search=args.search, seed=args.seed,
                         eval_at=() if args.no_cost else None, tpe_evals=args.tpe_evals)
    except (TypeError, ValueError) as exc:
        raise CLIError(str(exc)) from exc
    atomic_write_json(directory / _SESSION, {"task": args.task, "task_kwargs": kwargs, "version": 1})
    sess = ActiveLearningSession.create(task, cfg, directory, initial=not args.manual)
    sess.save()
    print(f"initialised {directory}: {sess.n_demos} demonstrations, strategy {cfg.strategy}")
    return 0


def _plot_query(sess, model, s_next: np.ndarray, path: Path) -> None:
    from experiments.common import use_agg

    use_agg()
    import matplotlib.pyplot as plt

    from lfd.context_active import BGMMContextModel

    space = sess.task.context_space
    ent_model = model if isinstance(model, BGMMContextModel) else BGMMContextModel().fit(
        sess.contexts, sess.trajectories, seed=sess._fit_seed())
    fig, ax = plt.subplots(figsize=(5, 4))
    if space.dim == 1:
        g = space.grid(200)
        ax.plot(g[:, 0], ent_model.score(g), color="C0")
        ax.scatter(sess.contexts[:, 0], ent_model.score(sess.contexts), marker="*", s=90, color="grey",
                   label="demonstrations", zorder=3)
        ax.axvline(s_next[0], color="red", label="next context")
        ax.set_xlabel(space.names[0])
        ax.set_ylabel("epistemic entropy (lower bound)")
    else:
        n = 40
        g = space.grid(n)
        H = ent_model.score(g).reshape(n, n)
        lo, hi = space.bounds[:, 0], space.bounds[:, 1]
        im = ax.imshow(H.T, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]), aspect="auto", cmap="viridis")
        fig.colorbar(im, ax=ax, label="epistemic entropy")
        ax.scatter(sess.contexts[:, 0], sess.contexts[:, 1], marker="*", s=120, color="grey", label="demonstrations")
        ax.scatter([s_next[0]], [s_next[1]], marker="*", s=200, color="red", label="next context")
        # Context marginal of each BGMM component (1-sigma ellipses), as in Fig. 7.11.
        bg = ent_model.bgmm
        w = bg.weights.detach().numpy()
        _, loc, scale, df = (t.detach().numpy() for t in bg.predictive_params())
        for k in range(loc.shape[0]):
            C = scale[k, :2, :2] * (df[k] / (df[k] - 2) if df[k] > 2 else 1.0)
            vals, vecs = np.linalg.eigh(C)
            ang = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
            from matplotlib.patches import Ellipse

            ax.add_patch(Ellipse(loc[k, :2], 2 * np.sqrt(vals[1]), 2 * np.sqrt(vals[0]), angle=ang,
                                 alpha=0.1 + 0.3 * float(w[k]), color="white", zorder=1))
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_xlabel(space.names[0])
        ax.set_ylabel(space.names[1])
    ax.legend(loc="best", fontsize=7)
    ax.set_title(f"{sess.n_demos} demonstrations")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    from experiments.common import atomic_write_bytes

    atomic_write_bytes(path, buf.getvalue())


def _cmd_query(args) -> int:
    directory = Path(args.dir)
    sess, _ = _load_session(directory)
    if sess.n_demos < 2:
        raise CLIError(f"the session has {sess.n_demos} demonstration(s); add at least 2 before querying")
    model = sess.fit()
    s, score = sess.query(model)
    print(json.dumps({"context": dict(zip(sess.task.context_space.names, map(float, s))), "score": score,
                      "strategy": sess.config.strategy, "n_demos": sess.n_demos}))
    if sess.task.context_space.dim <= 2:
        _plot_query(sess, model, s, directory / "query.png")
        print(f"heatmap: {directory / 'query.png'}")
    return 0


def _read_demo(path: Path, n_context: int) -> tuple[np.ndarray | None, np.ndarray]:
    if not path.exists():
        raise CLIError(f"demonstration file {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            files = set(z.files)
            if "trajectory" not in files:
                raise CLIError(f"{path}: expected a key 'trajectory' (T, D), found {sorted(files)}")
            traj = np.asarray(z["trajectory"])
            ctx = np.asarray(z["context"]) if "context" in files else None
    except CLIError:
        raise
    except Exception as exc:  # not a zip, truncated, pickled objects...
        raise CLIError(f"{path} is not a readable .npz demonstration file: {exc}") from exc
    if not np.issubdtype(traj.dtype, np.number):
        raise CLIError(f"{path}: 'trajectory' must be numeric, got dtype {traj.dtype}")
    if ctx is not None:
        if not np.issubdtype(ctx.dtype, np.number) or ctx.reshape(-1).shape != (n_context,):
            raise CLIError(f"{path}: 'context' must hold {n_context} numbers, got shape {ctx.shape}")
        ctx = ctx.astype(np.float64).reshape(-1)
    return ctx, traj.astype(np.float64)


def _cmd_add(args) -> int:
    directory = Path(args.dir)
    sess, _ = _load_session(directory)
    ctx, traj = _read_demo(Path(args.demo), sess.task.context_space.dim)
    if args.context is not None:
        ctx = np.asarray(args.context, dtype=np.float64)
    if ctx is None:
        raise CLIError("no context: give --context or store 'context' in the demonstration file")
    try:
        sess.add_demonstration(ctx, traj, source=str(args.demo))
    except ValueError as exc:
        raise CLIError(f"{args.demo}: {exc}") from exc
    if sess.n_demos >= 2:
        model = sess.fit()
        rec = sess.evaluate(model, with_cost=False)
        rec.update(query=ctx.tolist(), score=None, source="manual")
        sess.history.append(rec)
    sess.save()
    print(f"added demonstration {sess.n_demos} at context {ctx.tolist()}")
    return 0


def _cmd_run(args) -> int:
    directory = Path(args.dir)
    sess, _ = _load_session(directory)
    if sess.n_demos < 2 and sess.n_demos > 0:
        raise CLIError("the session has 1 demonstration; add another or re-init")
    sess.run(args.iterations, progress=not args.no_progress)
    last = sess.history[-1]
    print(f"{sess.n_requested} requested demonstrations; mean epistemic entropy {last['mean_entropy']:.3f}")
    return 0


def _cmd_status(args) -> int:
    directory = Path(args.dir)
    sess, spec = _load_session(directory)
    print(f"task {spec['task']}  strategy {sess.config.strategy}  demonstrations {sess.n_demos}")
    print(f"{'n_demos':>7} {'requested':>9} {'query':>24} {'score':>10} {'entropy':>10} {'cost':>8}")
    for h in sess.history:
        q = "-" if h.get("query") is None else ",".join(f"{v:.3f}" for v in h["query"])
        sc = "-" if h.get("score") is None else f"{h['score']:.3f}"
        co = "-" if h.get("cost") is None else f"{h['cost']:.2f}"
        print(f"{h['n_demos']:>7} {h['n_requested']:>9} {q:>24} {sc:>10} {h['mean_entropy']:>10.3f} {co:>8}")
    from experiments.common import atomic_write_bytes, use_agg

    use_agg()
    import matplotlib.pyplot as plt

    from lfd.context_active import curves

    fig, axes = plt.subplots(1, 2, figsize=(8, 3))
    x, y = curves(sess.history, "mean_entropy")
    axes[0].plot([h["n_demos"] for h in sess.history], [h["mean_entropy"] for h in sess.history], "o-")
    axes[0].set_xlabel("demonstrations")
    axes[0].set_ylabel("mean epistemic entropy")
    x, y = curves(sess.history, "cost")
    if x.size:
        axes[1].plot(x, y, "o-")
    axes[1].set_xlabel("requested demonstrations")
    axes[1].set_ylabel("task cost")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(directory / "status.png", buf.getvalue())
    print(f"curves: {directory / 'status.png'}")
    return 0


def _active_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lfd-active", description="Active learning of context-conditioned ProMPs "
                                "(thesis Section 7.4).")
    sub = p.add_subparsers(dest="cmd", required=True)
    q = sub.add_parser("init", help="create a session")
    q.add_argument("dir")
    q.add_argument("--task", required=True, help="MODULE:CLASS implementing lfd.context_active.Task")
    q.add_argument("--task-arg", action="append", metavar="KEY=VALUE", help="task constructor argument")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--strategy", default="ours", help="ours | random | gp | conkey19")
    q.add_argument("--search", default="grid", help="grid | tpe")
    q.add_argument("--n-init", type=int, default=2)
    q.add_argument("--tpe-evals", type=int, default=60)
    q.add_argument("--manual", action="store_true", help="no automatic initial demonstrations")
    q.add_argument("--no-cost", action="store_true", help="never execute the task to measure its cost")
    q.add_argument("--force", action="store_true", help="overwrite an existing session")
    q.set_defaults(func=_cmd_init)
    q = sub.add_parser("query", help="print the next context to demonstrate")
    q.add_argument("dir")
    q.set_defaults(func=_cmd_query)
    q = sub.add_parser("add", help="add a recorded demonstration")
    q.add_argument("dir")
    q.add_argument("--demo", required=True, help=".npz with 'trajectory' (T, D) [and 'context' (D_s,)]")
    q.add_argument("--context", type=float, nargs="+", default=None)
    q.set_defaults(func=_cmd_add)
    q = sub.add_parser("run", help="automatic loop with the task's demonstrator")
    q.add_argument("dir")
    q.add_argument("--iterations", type=int, required=True, help="total requested demonstrations to reach")
    q.add_argument("--no-progress", action="store_true")
    q.set_defaults(func=_cmd_run)
    q = sub.add_parser("status", help="history table and curves")
    q.add_argument("dir")
    q.set_defaults(func=_cmd_status)
    return p


def _dispatch(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> int:
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CLIError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def main_active(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``lfd-active``; returns the exit status (the console script exits with it)."""
    code = _dispatch(_active_parser(), argv)
    if argv is None:
        sys.exit(code)
    return code


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m lfd.cli active|train ...``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in ("active", "train"):
        print("usage: python -m lfd.cli active|train ...", file=sys.stderr)
        return 2
    if argv[0] == "active":
        return main_active(argv[1:])
    from lfd.train_cli import main_train

    return main_train(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
