"""Command-line tool ``lfd-train``: fit movement models and policies from demonstration files.

::

    lfd-train promp --data FILE.npz --out MODEL.pt [--weight-model gaussian|gmm|bgmm] [--n-basis 20] ...

    lfd-train bgmm --data FILE.npz --out MODEL.pt [--n-components 5] [--dt DT] [--device cpu]
    lfd-train finetune --model MODEL.pt --kind promp|bgmm --out DIR [--controller lqt|esls|ilqr]
                       [--viapoint PHASE V ...] [--box-lower V ...] [--box-upper V ...]
                       [--steps 100] [--lr 0.01] [--kl-weight 1.0] [--data FILE.npz] [--device cpu]

``promp`` fits a ProMP (Gaussian, GMM or BGMM weights, with contexts if the file has them) to
``trajectories`` (N, T, D) [``contexts`` (N, D_s)] and saves its state dict (load with
``torch.load(..., weights_only=True)`` into ``ProMP(D, n_basis)``). The default weight model is
``gaussian``, as :meth:`anticipatory.lfd.promp.ProMP.fit`'s. Every model is fitted in standardised
coordinates (``ProMP.fit(standardize=True)``: weights divided by their pooled std, contexts by
their range) and mapped back exactly, so the fit and the priors (``--weight-std``,
``--context-std``) do not depend on the data's units; the BGMM's ``ν₀ = D + 2`` keeps every
predictive component's ``df ≥ 3`` (finite variance). An ``(N, D, T)`` array (more dimensions than
samples) is refused with a hint.

``bgmm`` fits a state-feedback policy p(u | x) (Section 7.2.1): a Bayesian GMM on the pairs
``[x_t, u_t]`` of every demonstration, with ``x_t`` the trajectory samples and ``u_t`` the
file's optional ``actions`` (N, T, D_u) or, without it, the velocities ``(x_{t+1} − x_t)/dt``
(``dt`` from the file, ``--dt``, or ``1/(T−1)``). It saves the state dict of a
:class:`anticipatory.lfd.trainable.TrainableBGMMPolicy` (load with ``TrainableBGMMPolicy.from_state_dict``).

``finetune`` trains a saved model through a controller on a task loss plus a term that keeps it
near the demonstrations (:mod:`anticipatory.lfd.training`): ``--kind promp`` (a ``promp`` output without
contexts): the controller (``lqt``, ``esls`` or ``ilqr``) tracks the ProMP's mean on a chain of
double integrators, the task loss is evaluated on the executed positions, the regulariser is
``KL(q ‖ p₀)`` of the weight distribution from the fitted one. ``--kind bgmm`` (a ``bgmm``
output): the policy's mean action drives ``x_{t+1} = x_t + dt·u`` from each demonstration's start
(``--data`` needed); the regulariser is the negative mean log-likelihood of the demonstrations'
state-action pairs. The task is a via-point (``--viapoint PHASE V_1 … V_D``) and/or a workspace
box (``--box-lower``/``--box-upper``). It writes ``DIR/model.pt``, ``DIR/history.json``,
``DIR/loss.png`` and ``DIR/checkpoint.pt``; rerunning the same command resumes from the checkpoint.

Errors in the input (bad files, bad arguments, a model that would not be finite) print
``error: ...`` and exit with status 2 without writing the output.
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

__all__ = ["main_train"]


class CLIError(ValueError):
    """A user error: printed as ``error: ...``, exit status 2."""


# ------------------------------------------------------------------------------ helpers
def _check_out(out: str | Path) -> Path:
    p = Path(out)
    if p.exists() and p.is_dir():
        raise CLIError(f"--out {p} is a directory; give a file path (e.g. {p / 'model.pt'})")
    if p.parent != Path("") and p.parent.exists() and not p.parent.is_dir():
        raise CLIError(f"--out {p}: parent {p.parent} is not a directory")
    return p


def _check_positive(name: str, value: int) -> None:
    if value < 1:
        raise CLIError(f"{name} must be a positive integer, got {value}")


def _load_npz(path: Path, required: Sequence[str], optional: Sequence[str] = ()) -> dict[str, np.ndarray]:
    from anticipatory.lfd.io import not_npz_reason

    if not path.exists():
        raise CLIError(f"data file {path} does not exist")
    if path.is_dir():
        raise CLIError(f"data file {path} is a directory")
    reason = not_npz_reason(path)
    if reason is not None:
        raise CLIError(reason)
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in required if k not in z.files]
            if missing:
                raise CLIError(f"{path}: expected key(s) {missing}, found {sorted(z.files)}")
            out = {k: np.asarray(z[k]) for k in (*required, *optional) if k in z.files}
    except CLIError:
        raise
    except Exception as exc:  # not a zip, truncated, pickled objects...
        raise CLIError(f"{path} is not a readable .npz file: {exc}") from exc
    for k, v in out.items():
        if not np.issubdtype(v.dtype, np.number):
            raise CLIError(f"{path}: {k!r} must be numeric, got dtype {v.dtype}")
        v = v.astype(np.float64)
        if not np.all(np.isfinite(v)):
            raise CLIError(f"{path}: {k!r} must be finite")
        out[k] = v
    return out


def _check_time_major(path: Path, Y: np.ndarray) -> None:
    """Refuse an ``(N, D, T)`` array: more dimensions than samples is what a transposed file looks like."""
    N, T, D = Y.shape
    if D > T:
        raise CLIError(f"{path}: 'trajectories' has shape {Y.shape}, read as N={N} demonstrations of T={T} "
                       f"samples in D={D} dimensions; if it is (N, D, T), save np.transpose(a, (0, 2, 1))")


def _save_state(path: Path, state: dict) -> None:
    import torch

    from anticipatory.lfd.io import atomic_write_bytes

    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


def _check_model_finite(module) -> None:
    """Refuse to save a model whose fitted state overflowed (e.g. data scaled by 1e200)."""
    import torch

    for name, t in module.state_dict().items():
        if torch.is_tensor(t) and t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise CLIError(
                f"the fitted model has non-finite values in {name!r} (the data's scale overflows "
                f"float64 covariances; rescale the demonstrations)"
            )


# ------------------------------------------------------------------------------ promp
def _cmd_promp(args) -> int:
    import torch

    from anticipatory.lfd.promp import ProMP

    _check_positive("--n-basis", args.n_basis)
    _check_positive("--n-components", args.n_components)
    out = _check_out(args.out)
    path = Path(args.data)
    d = _load_npz(path, ["trajectories"], [] if args.no_contexts else ["contexts"])
    Y, S = d["trajectories"], d.get("contexts")
    if Y.ndim != 3 or Y.shape[0] < 2:
        raise CLIError(f"{path}: 'trajectories' must be (N, T, D) with N >= 2, got {Y.shape}")
    _check_time_major(path, Y)
    if S is not None:
        S = S.reshape(S.shape[0], -1)
        if S.shape[0] != Y.shape[0]:
            raise CLIError(f"{path}: 'contexts' has {S.shape[0]} rows, 'trajectories' has {Y.shape[0]}")
    for name, v in (("--weight-std", args.weight_std), ("--context-std", args.context_std)):
        if not (v > 0 and np.isfinite(v)):
            raise CLIError(f"{name} must be a positive number, got {v}")
    try:
        promp = ProMP(n_dims=Y.shape[2], n_basis=args.n_basis)
        kw: dict[str, Any] = {}
        if args.weight_model == "bgmm":
            ds = 0 if S is None else S.shape[1]
            # The fit is standardised (weights / their pooled std, contexts / their range), so these
            # prior standard deviations are relative to the data's spread, not in its units.
            kw["prior_std"] = [args.context_std] * ds + [args.weight_std] * promp.n_weights
            # nu_0 = D + 2: every component's predictive Student-t has df = nu_0 + N_k + 1 - D >= 3
            # (Eq. 7.3), so its covariance df/(df - 2) * scale is finite; scikit-learn's nu_0 = D gives
            # df = N_k + 1 = 2 for a component that holds one demonstration (infinite variance).
            kw["degrees_of_freedom_prior"] = float(ds + promp.n_weights + 2)
            kw["mean_precision_prior"] = 1e-3  # vague, as the context models (components on their data)
        with np.errstate(all="ignore"):
            promp.fit(torch.as_tensor(Y), contexts=None if S is None else torch.as_tensor(S),
                      weight_model=args.weight_model, n_components=args.n_components, seed=args.seed,
                      standardize=True, **kw)
    except (TypeError, ValueError, FloatingPointError, np.linalg.LinAlgError, torch.linalg.LinAlgError) as exc:
        raise CLIError(f"cannot fit the ProMP: {exc}") from exc
    _check_model_finite(promp)
    if promp.is_student_t and bool((promp.df <= 2).any()):  # pragma: no cover - nu_0 above rules it out
        raise CLIError(f"the fitted predictive has df {promp.df.tolist()} <= 2 (infinite variance); "
                       f"use fewer --n-components or --weight-model gaussian")
    _save_state(out, promp.state_dict())
    print(json.dumps({"out": str(out), "n_demos": int(Y.shape[0]), "T": int(Y.shape[1]), "D": int(Y.shape[2]),
                      "n_basis": args.n_basis, "weight_model": args.weight_model,
                      "n_components": int(promp.n_components), "n_context": int(promp.n_context)}))
    return 0


# ------------------------------------------------------------------------------ device
def _device(name: str):
    import torch

    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError) as exc:
        raise CLIError(f"--device {name!r} is not a torch device: {exc}") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise CLIError(f"--device {name}: CUDA is not available")
    return dev


# ------------------------------------------------------------------------------ bgmm
def _state_actions(Y: np.ndarray, A: np.ndarray | None, dt: float) -> tuple[np.ndarray, np.ndarray]:
    if A is not None:
        if A.ndim != 3 or A.shape[:2] != Y.shape[:2]:
            raise CLIError(f"'actions' must be (N, T, D_u) with (N, T) = {Y.shape[:2]}, got {A.shape}")
        return Y.reshape(-1, Y.shape[2]), A.reshape(-1, A.shape[2])
    vel = (Y[:, 1:] - Y[:, :-1]) / dt  # (N, T-1, D)
    return Y[:, :-1].reshape(-1, Y.shape[2]), vel.reshape(-1, Y.shape[2])


def _demo_dt(d: dict, T: int, dt: float | None) -> float:
    if dt is not None:
        if not (dt > 0 and np.isfinite(dt)):
            raise CLIError(f"--dt must be positive, got {dt}")
        return float(dt)
    if "dt" in d:
        return float(np.asarray(d["dt"]).reshape(()))
    return 1.0 / (T - 1)


def _cmd_bgmm(args) -> int:
    import torch

    from anticipatory.lfd.policies import BGMMPolicy
    from anticipatory.lfd.trainable import TrainableBGMMPolicy

    _check_positive("--n-components", args.n_components)
    out = _check_out(args.out)
    dev = _device(args.device)
    path = Path(args.data)
    d = _load_npz(path, ["trajectories"], ["actions", "dt"])
    Y = d["trajectories"]
    if Y.ndim == 3:
        _check_time_major(path, Y)
    if Y.ndim != 3 or Y.shape[0] < 1 or Y.shape[1] < 3:
        raise CLIError(f"{path}: 'trajectories' must be (N, T, D) with T >= 3, got {Y.shape}")
    dt = _demo_dt(d, Y.shape[1], args.dt)
    X, U = _state_actions(Y, d.get("actions"), dt)
    try:
        pol = BGMMPolicy.fit(torch.as_tensor(X), torch.as_tensor(U), n_components=args.n_components,
                             n_demos=int(Y.shape[0]), random_state=args.seed)  # fmt: skip
        tp = TrainableBGMMPolicy(pol).to(dev)
    except (TypeError, ValueError, torch.linalg.LinAlgError) as exc:
        raise CLIError(f"cannot fit the BGMM policy: {exc}") from exc
    _check_model_finite(tp)
    _save_state(out, {k: v.cpu() if torch.is_tensor(v) else v for k, v in tp.state_dict().items()})
    print(json.dumps({"out": str(out), "n_pairs": int(X.shape[0]), "dim_x": tp.dim_x, "dim_u": tp.dim_u,
                      "n_components": int(tp.loc.shape[0]), "dt": dt}))  # fmt: skip
    return 0


# ------------------------------------------------------------------------------ finetune
def _task_loss(args, D: int):
    import torch

    from anticipatory.lfd.training import box_loss, viapoint_loss

    terms = []
    if args.viapoint is not None:
        if len(args.viapoint) != D + 1:
            raise CLIError(f"--viapoint needs PHASE and {D} values, got {len(args.viapoint)} numbers")
        phase, point = float(args.viapoint[0]), torch.tensor(args.viapoint[1:], dtype=torch.float64)
        if not 0 <= phase <= 1:
            raise CLIError(f"--viapoint PHASE must lie in [0, 1], got {phase}")
        terms.append(("viapoint", lambda traj: viapoint_loss(traj, phase, point.to(traj))))
    if args.box_lower is not None or args.box_upper is not None:
        lo = args.box_lower if args.box_lower is not None else [-np.inf] * D
        hi = args.box_upper if args.box_upper is not None else [np.inf] * D
        if len(lo) != D or len(hi) != D:
            raise CLIError(f"--box-lower/--box-upper need {D} values each")
        terms.append(("box", lambda traj: box_loss(traj, lo, hi)))
    if not terms:
        raise CLIError("give a task: --viapoint and/or --box-lower/--box-upper")

    def task(traj):
        parts = {name: fn(traj) for name, fn in terms}
        return sum(parts.values()), parts

    return task


def _plot_history(path: Path, hist) -> None:
    import matplotlib

    from anticipatory.lfd.io import atomic_write_bytes

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    steps = np.arange(1, len(hist.loss) + 1)
    ax.semilogy(steps, np.maximum(hist.loss, 1e-16), label="total")
    for k, v in hist.parts.items():
        ax.semilogy(steps, np.maximum(v, 1e-16), label=k, lw=1)
    ax.set_xlabel("optimisation step")
    ax.set_ylabel("loss (task units²)")
    ax.legend(fontsize=7)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _check_checkpoint(path: Path, model) -> None:
    """A checkpoint to resume from must be a plain-tensor file of this model (never unpickled)."""
    import torch

    if not path.exists():
        return
    try:
        state = torch.load(path, weights_only=True)
    except Exception as exc:
        raise CLIError(f"{path} is not a checkpoint of `lfd-train finetune` (refused to unpickle it: "
                       f"{type(exc).__name__}); remove it or use another --out") from exc
    ok = isinstance(state, dict) and {"model", "optimizer", "history", "rng"} <= set(state) \
        and isinstance(state["model"], dict)
    if ok:
        mine = {k: v for k, v in model.state_dict().items() if torch.is_tensor(v)}
        theirs = {k: v for k, v in state["model"].items() if torch.is_tensor(v)}
        ok = mine.keys() == theirs.keys() and all(mine[k].shape == theirs[k].shape for k in mine)
    if not ok:
        raise CLIError(f"{path} is not a checkpoint of this model; remove it or use another --out")


def _cmd_finetune(args) -> int:
    import torch

    from anticipatory.lfd.io import atomic_write_bytes, to_jsonable
    from anticipatory.lfd.training import promp_kl, rollout_policy, track_reference, train

    _check_positive("--steps", args.steps)
    if not (args.lr > 0 and args.kl_weight >= 0):
        raise CLIError(f"need --lr > 0 and --kl-weight >= 0, got {args.lr}, {args.kl_weight}")
    dev = _device(args.device)
    outdir = Path(args.out)
    if outdir.exists() and not outdir.is_dir():
        raise CLIError(f"--out {outdir} must be a directory")
    mpath = Path(args.model)
    if not mpath.exists():
        raise CLIError(f"model file {mpath} does not exist")
    try:
        state = torch.load(mpath, weights_only=True)
    except Exception as exc:
        first = str(exc).strip().splitlines()[-1:] or [""]
        detail = "refused to unpickle it" if "weights_only" in str(exc).lower() or "Unpickler" in str(exc) \
            else f"{type(exc).__name__}: {first[0]}"
        raise CLIError(f"{mpath} is not a readable model file ({detail}; only plain tensor files from "
                       f"`lfd-train` are loaded)") from exc
    if not isinstance(state, dict):
        raise CLIError(f"{mpath} is not a state dict (from `lfd-train promp` or `lfd-train bgmm`)")
    if args.controller is None:
        args.controller = "lqt" if args.kind == "promp" else "policy"
    if args.kind == "bgmm" and args.controller != "policy":
        raise CLIError(f"--kind bgmm runs the policy itself (--controller policy), got {args.controller!r}")
    report: dict[str, Any] = {"kind": args.kind, "controller": args.controller}
    if args.kind == "promp":
        from anticipatory.lfd.promp import ProMP
        from anticipatory.lfd.trainable import TrainableProMP

        try:
            cfg = state["_extra_state"]
            promp = ProMP(int(cfg["n_dims"]), int(cfg["n_basis"]))
            promp.load_state_dict(state)
            model = TrainableProMP(promp).to(dev)
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise CLIError(f"{mpath} is not a ProMP state dict (from `lfd-train promp`): {exc}") from exc
        if model.n_context:
            raise CLIError("finetune needs a ProMP without contexts (fit with --no-contexts)")
        if args.controller not in ("lqt", "esls", "ilqr"):
            raise CLIError(f"--controller must be lqt, esls or ilqr for a ProMP, got {args.controller!r}")
        m0, C0 = (t.detach() for t in model.weight_gaussian())
        # The task loss sees only the mean trajectory (means and mixing weights): the covariances
        # stay the fitted ones. Training them would only follow round-off: at q = p₀ the KL's
        # gradient in the covariance is zero analytically, but ~1e-16 / (the ridge of a rank-deficient
        # covariance) numerically, which Adam's normalised steps turn into moves of size lr.
        model.parametrizations.covs.original.requires_grad_(False)
        # Adam's steps are ~lr in the parameters' units: the means move at lr x the weights' spread,
        # so the same --lr works in metres and in millimetres.
        spread = float(torch.sqrt(torch.diagonal(C0).mean()))
        lr_scale = {"means": spread} if spread > 0 and np.isfinite(spread) else None
        D, T = model.n_dims, args.n_steps
        task = _task_loss(args, D)
        dt = 1.0 / (T - 1)
        # The task loss is in the data's units² and the KL in nats: with --task-scale spread the task
        # loss is divided by the fitted model's mean positional variance (diag Φ Σ Φᵀ over the T
        # steps), i.e. measured in the demonstrations' own spread, so that the objective, and what
        # the optimiser does, is the same in metres and in millimetres.
        phi = promp.basis_matrix(T, kron=True, dtype=C0.dtype, device=C0.device)  # (T·D, M·D)
        pos_var = float(torch.einsum("ij,jk,ik->i", phi, C0, phi).mean())
        if args.task_scale == "spread" and not (pos_var > 0 and np.isfinite(pos_var)):
            raise CLIError(f"the model's positional variance is {pos_var}; use --task-scale none")
        task_div = pos_var if args.task_scale == "spread" else 1.0
        report["task_scale"] = task_div

        def executed(mdl):
            return track_reference(mdl(T), args.controller, dt=dt)

        def loss_fn(mdl):
            t_loss, parts = task(executed(mdl))
            kl = promp_kl(mdl, m0, C0, floor=args.kl_floor)
            return t_loss / task_div + args.kl_weight * kl, {"task": t_loss, "kl": kl, **parts}
    elif args.kind == "bgmm":
        from anticipatory.lfd.trainable import TrainableBGMMPolicy

        try:
            model = TrainableBGMMPolicy.from_state_dict(state).to(dev)
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise CLIError(f"{mpath} is not a BGMM policy state dict (from `lfd-train bgmm`): {exc}") from exc
        if args.data is None:
            raise CLIError("--kind bgmm needs --data (the demonstrations: starts and likelihood term)")
        d = _load_npz(Path(args.data), ["trajectories"], ["actions", "dt"])
        Y = d["trajectories"]
        if Y.ndim != 3 or Y.shape[2] != model.dim_x:
            raise CLIError(f"'trajectories' must be (N, T, {model.dim_x}), got {Y.shape}")
        if model.dim_u != model.dim_x:
            raise CLIError("--kind bgmm fine-tunes velocity policies (dim_u = dim_x)")
        dt = _demo_dt(d, Y.shape[1], args.dt)
        Xd, Ud = (torch.as_tensor(a, device=dev) for a in _state_actions(Y, d.get("actions"), dt))
        starts = torch.as_tensor(Y[:, 0], device=dev)
        D, T = model.dim_x, Y.shape[1]
        task = _task_loss(args, D)
        eye = torch.eye(D, dtype=torch.float64, device=dev)

        def executed(mdl):
            return torch.stack([rollout_policy(mdl, eye, dt * eye, s, T - 1)[0] for s in starts])

        def loss_fn(mdl):
            trajs = executed(mdl)
            parts_all = [task(tr) for tr in trajs]
            t_loss = sum(p[0] for p in parts_all) / len(parts_all)
            nll = -mdl.log_prob(Xd, Ud).mean()
            return t_loss + args.kl_weight * nll, {"task": t_loss, "nll": nll}
        lr_scale = None
    else:  # pragma: no cover - argparse choices
        raise CLIError(f"unknown --kind {args.kind}")
    with torch.no_grad():
        before, before_parts = loss_fn(model)
    _check_checkpoint(outdir / "checkpoint.pt", model)
    outdir.mkdir(parents=True, exist_ok=True)
    try:
        hist = train(model, loss_fn, args.steps, lr=args.lr, checkpoint=outdir / "checkpoint.pt",
                     checkpoint_every=args.checkpoint_every, progress=not args.no_progress,
                     lr_scale=lr_scale)  # fmt: skip
    except FloatingPointError as exc:
        raise CLIError(str(exc)) from exc
    with torch.no_grad():
        after, after_parts = loss_fn(model)
    _check_model_finite(model)
    if not float(after) < float(before):
        raise CLIError(f"fine-tuning did not lower its loss ({float(before):.6g} -> {float(after):.6g} after "
                       f"{hist.step} steps); {outdir / 'model.pt'} not written. Try a smaller --lr or --kl-weight "
                       f"(and remove {outdir / 'checkpoint.pt'} to start again)")
    _save_state(outdir / "model.pt", {k: v.cpu() if torch.is_tensor(v) else v for k, v in model.state_dict().items()})
    _plot_history(outdir / "loss.png", hist)
    report.update(steps=hist.step, before={"loss": before, **before_parts}, after={"loss": after, **after_parts})
    atomic_write_bytes(outdir / "history.json", json.dumps(to_jsonable({**report, "history": hist.as_dict()}),
                                                           indent=1).encode())  # fmt: skip
    print(json.dumps(to_jsonable(report)))
    return 0


# ------------------------------------------------------------------------------ parser
def _train_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lfd-train", description="Train movement models from demonstration files.")
    sub = p.add_subparsers(dest="cmd", required=True)
    q = sub.add_parser("promp", help="fit a ProMP / BGMM-ProMP")
    q.add_argument("--data", required=True, help=".npz with 'trajectories' (N, T, D) [and 'contexts' (N, D_s)]")
    q.add_argument("--out", required=True, help="output state dict (.pt)")
    q.add_argument("--weight-model", default="gaussian", choices=["gaussian", "gmm", "bgmm"],
                   help="distribution over the (context, weight) vectors (default gaussian, as ProMP.fit); "
                   "every model is fitted in standardised coordinates, so the result does not depend on "
                   "the data's units")
    q.add_argument("--n-basis", type=int, default=20, help="RBF basis functions per dimension (default 20)")
    q.add_argument("--n-components", type=int, default=5,
                   help="mixture components for gmm/bgmm (bgmm: at most; default 5)")
    q.add_argument("--context-std", type=float, default=0.1,
                   help="bgmm: prior std of the contexts, in units of the contexts' range (default 0.1)")
    q.add_argument("--weight-std", type=float, default=1.0,
                   help="bgmm: prior std of the weights, in units of the weights' pooled std (default 1.0)")
    q.add_argument("--no-contexts", action="store_true", help="ignore 'contexts' in the file")
    q.add_argument("--seed", type=int, default=0, help="random state of the gmm/bgmm initialisation")
    q.set_defaults(func=_cmd_promp)
    q = sub.add_parser("bgmm", help="fit a state-feedback BGMM policy p(u | x) (Section 7.2.1)")
    q.add_argument("--data", required=True, help=".npz with 'trajectories' (N, T, D) [and 'actions' (N, T, D_u)]")
    q.add_argument("--out", required=True, help="output state dict (.pt) of a TrainableBGMMPolicy")
    q.add_argument("--n-components", type=int, default=5, help="at most this many BGMM components (default 5)")
    q.add_argument("--dt", type=float, default=None,
                   help="sampling period in seconds for velocity actions (default: the file's 'dt', else 1/(T-1))")
    q.add_argument("--device", default="cpu", help="torch device of the saved policy (default cpu)")
    q.add_argument("--seed", type=int, default=0, help="random state of the BGMM initialisation")
    q.set_defaults(func=_cmd_bgmm)
    q = sub.add_parser("finetune", help="fine-tune a ProMP or BGMM policy through a controller")
    q.add_argument("--model", required=True, help="a state dict from `lfd-train promp` or `lfd-train bgmm`")
    q.add_argument("--kind", required=True, choices=["promp", "bgmm"],
                   help="what --model holds: a `lfd-train promp` or a `lfd-train bgmm` output")
    q.add_argument("--out", required=True, help="output directory (model.pt, history.json, loss.png, checkpoint.pt)")
    q.add_argument("--controller", default=None, help="lqt (default) | esls | ilqr for promp; policy for bgmm")
    q.add_argument("--data", default=None, help="demonstrations (.npz), needed for --kind bgmm")
    q.add_argument("--viapoint", type=float, nargs="+", default=None, metavar="V",
                   help="PHASE V_1 ... V_D: pass through V (data units) at PHASE in [0, 1]")
    q.add_argument("--box-lower", type=float, nargs="+", default=None, help="D lower bounds of a box (data units)")
    q.add_argument("--box-upper", type=float, nargs="+", default=None, help="D upper bounds of a box (data units)")
    q.add_argument("--steps", type=int, default=100, help="total Adam steps (a rerun resumes; default 100)")
    q.add_argument("--lr", type=float, default=0.01,
                   help="Adam learning rate; for --kind promp the means move in units of the weights' "
                   "spread (so it does not depend on the data's units); default 0.01")
    q.add_argument("--kl-weight", type=float, default=1.0,
                   help="weight of the regulariser (promp: KL in nats; bgmm: mean negative log-likelihood)")
    q.add_argument("--kl-floor", type=float, default=1e-2,
                   help="promp: isotropic floor of the KL, relative to the fitted weights' mean variance "
                   "(a covariance fitted to N demonstrations has rank N-1; 0 = exact KL)")
    q.add_argument("--task-scale", default="spread", choices=["spread", "none"],
                   help="promp: divide the task loss by the model's mean positional variance (spread, "
                   "default: unit-free, comparable with the KL) or not (none: data units²)")
    q.add_argument("--n-steps", type=int, default=50, help="time steps of the executed ProMP trajectory")
    q.add_argument("--dt", type=float, default=None, help="bgmm: sampling period in seconds (default: the file's)")
    q.add_argument("--checkpoint-every", type=int, default=10, help="save DIR/checkpoint.pt every N steps")
    q.add_argument("--device", default="cpu", help="torch device for the training (default cpu)")
    q.add_argument("--no-progress", action="store_true", help="no progress bar")
    q.set_defaults(func=_cmd_finetune)
    return p


def _one_line(msg: str) -> str:
    """An error message on one line (torch's unpickling errors span six)."""
    import re

    return " ".join(re.sub(r"\x1b\[[0-9;]*m", "", str(msg)).split())


def main_train(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``lfd-train``; returns the exit status (the console script exits with it)."""
    import os
    import warnings

    from anticipatory.lfd.console import safe_streams

    safe_streams()  # an ascii terminal gets escapes, never a UnicodeEncodeError after the model was written
    parser = _train_parser()
    args = parser.parse_args(argv)

    def _warning_line(message, category, filename, lineno, file=None, line=None):  # one line per warning
        print(f"warning: {_one_line(message)}", file=sys.stderr)

    try:
        with np.errstate(over="ignore", invalid="ignore", divide="ignore", under="ignore"), \
                warnings.catch_warnings():
            warnings.showwarning = _warning_line
            code = int(args.func(args) or 0)  # overflow is reported by the checks, not by numpy warnings
    except CLIError as exc:
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        code = 2
    except KeyboardInterrupt:
        print("error: interrupted (the last checkpoint is kept)", file=sys.stderr)
        code = 130
    except Exception as exc:  # anything else: still one line, exit 2 (LFD_DEBUG=1 shows the traceback)
        if os.environ.get("LFD_DEBUG"):
            raise
        if isinstance(exc, OSError) and exc.filename:
            msg = f"{type(exc).__name__} {exc.filename}: {exc.strerror or exc}"
        else:
            msg = f"{type(exc).__name__}: {exc}"
        print(f"error: {_one_line(msg)}", file=sys.stderr)
        code = 2
    if argv is None:
        sys.exit(code)
    return code


if __name__ == "__main__":
    sys.exit(main_train())
