"""Command-line tool ``lfd-train``: fit movement models and policies from demonstration files.

::

    lfd-train promp --data FILE.npz --out MODEL.pt [--weight-model bgmm] [--n-basis 20] ...

``promp`` fits a ProMP (Gaussian, GMM or BGMM weights, with contexts if the file has them) to
``trajectories`` (N, T, D) [``contexts`` (N, D_s)] and saves its state dict (load with
``torch.load(..., weights_only=True)`` into ``ProMP(D, n_basis)``).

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
    if not path.exists():
        raise CLIError(f"data file {path} does not exist")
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


def _save_state(path: Path, state: dict) -> None:
    import torch

    from lfd.io import atomic_write_bytes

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

    from lfd.promp import ProMP

    _check_positive("--n-basis", args.n_basis)
    _check_positive("--n-components", args.n_components)
    out = _check_out(args.out)
    path = Path(args.data)
    d = _load_npz(path, ["trajectories"], [] if args.no_contexts else ["contexts"])
    Y, S = d["trajectories"], d.get("contexts")
    if Y.ndim != 3 or Y.shape[0] < 2:
        raise CLIError(f"{path}: 'trajectories' must be (N, T, D) with N >= 2, got {Y.shape}")
    if S is not None:
        S = S.reshape(S.shape[0], -1)
        if S.shape[0] != Y.shape[0]:
            raise CLIError(f"{path}: 'contexts' has {S.shape[0]} rows, 'trajectories' has {Y.shape[0]}")
    try:
        promp = ProMP(n_dims=Y.shape[2], n_basis=args.n_basis)
        kw: dict[str, Any] = {}
        if args.weight_model == "bgmm":
            ds = 0 if S is None else S.shape[1]
            kw["prior_std"] = [args.context_std] * ds + [args.weight_std] * promp.n_weights
        promp.fit(torch.as_tensor(Y), contexts=None if S is None else torch.as_tensor(S),
                  weight_model=args.weight_model, n_components=args.n_components, seed=args.seed, **kw)
    except (TypeError, ValueError, FloatingPointError, np.linalg.LinAlgError, torch.linalg.LinAlgError) as exc:
        raise CLIError(f"cannot fit the ProMP: {exc}") from exc
    _check_model_finite(promp)
    _save_state(out, promp.state_dict())
    print(json.dumps({"out": str(out), "n_demos": int(Y.shape[0]), "T": int(Y.shape[1]), "D": int(Y.shape[2]),
                      "n_basis": args.n_basis, "weight_model": args.weight_model,
                      "n_components": int(promp.n_components), "n_context": int(promp.n_context)}))
    return 0


# ------------------------------------------------------------------------------ parser
def _train_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lfd-train", description="Train movement models from demonstration files.")
    sub = p.add_subparsers(dest="cmd", required=True)
    q = sub.add_parser("promp", help="fit a ProMP / BGMM-ProMP")
    q.add_argument("--data", required=True, help=".npz with 'trajectories' (N, T, D) [and 'contexts' (N, D_s)]")
    q.add_argument("--out", required=True, help="output state dict (.pt)")
    q.add_argument("--weight-model", default="bgmm", choices=["gaussian", "gmm", "bgmm"])
    q.add_argument("--n-basis", type=int, default=20)
    q.add_argument("--n-components", type=int, default=5)
    q.add_argument("--context-std", type=float, default=0.1)
    q.add_argument("--weight-std", type=float, default=1.0)
    q.add_argument("--no-contexts", action="store_true", help="ignore 'contexts' in the file")
    q.add_argument("--seed", type=int, default=0)
    q.set_defaults(func=_cmd_promp)
    return p


def main_train(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``lfd-train``; returns the exit status (the console script exits with it)."""
    parser = _train_parser()
    args = parser.parse_args(argv)
    try:
        code = int(args.func(args) or 0)
    except CLIError as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 2
    if argv is None:
        sys.exit(code)
    return code


if __name__ == "__main__":
    sys.exit(main_train())
