"""Training loops: fine-tuning movement models and policies through differentiable controllers.

The loop (:func:`train`) is generic: a module, a loss closure returning ``(total, parts)``, Adam,
tqdm progress, and resumable checkpoints (model, optimiser, step, history and RNG state written
atomically every ``checkpoint_every`` steps; a rerun with the same checkpoint path continues from the
last saved step and ends with the same parameters as an uninterrupted run).

The pieces of a fine-tuning loss (Section 8.3's outlook: demonstrations → model → controller →
task loss, gradients back to the model):

- :func:`track_reference`: the trajectory that a controller (``"lqt"``, ``"esls"`` or ``"ilqr"``)
  executes when it tracks a reference (e.g. a ProMP's mean) on a chain of double integrators;
  differentiable in the reference (closed form for LQT/eSLS, implicit KKT differentiation for iLQR,
  :mod:`anticipatory.control.implicit`).
- :func:`viapoint_loss`, :func:`box_loss`: task losses on a trajectory.
- :func:`promp_kl`: KL of the fine-tuned ProMP's (moment-matched) weight distribution from the
  fitted one, keeping it near the demonstrations.
- :func:`rollout_policy`: closed-loop rollout of a state-feedback policy (BGMM / PoE) on linear
  dynamics.
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor, nn

from anticipatory.control.dynamics import double_integrator
from anticipatory.control.options import Option
from anticipatory.lfd.io import atomic_write_bytes
from anticipatory.lfd.trainable import TrainableProMP, gaussian_kl

__all__ = [
    "Controller",
    "TrainHistory",
    "train",
    "track_reference",
    "viapoint_loss",
    "box_loss",
    "promp_kl",
    "rollout_policy",
]


class Controller(Option):
    """Controllers a reference can be tracked with (:func:`track_reference`)."""

    __option__ = "controller"

    LQT = "lqt"
    ESLS = "esls"
    ILQR = "ilqr"


@dataclass
class TrainHistory:
    """Per-step records of :func:`train`: ``loss`` and one list per loss part; ``step`` done so far."""

    loss: list[float] = field(default_factory=list)
    parts: dict[str, list[float]] = field(default_factory=dict)
    step: int = 0

    def as_dict(self) -> dict:
        return {"loss": list(self.loss), "parts": {k: list(v) for k, v in self.parts.items()}, "step": self.step}

    @classmethod
    def from_dict(cls, d: dict) -> TrainHistory:
        return cls(list(d["loss"]), {k: list(v) for k, v in d["parts"].items()}, int(d["step"]))


def _save_checkpoint(path: Path, model: nn.Module, opt: torch.optim.Optimizer, hist: TrainHistory) -> None:
    buf = io.BytesIO()
    torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "history": hist.as_dict(),
                "rng": torch.get_rng_state()}, buf)  # fmt: skip
    atomic_write_bytes(path, buf.getvalue())


def train(
    model: nn.Module,
    loss_fn: Callable[[nn.Module], tuple[Tensor, dict[str, Tensor]]],
    steps: int,
    lr: float = 1e-2,
    checkpoint: str | Path | None = None,
    checkpoint_every: int = 10,
    progress: bool = True,
    callback: Callable[[int, float], None] | None = None,
    lr_scale: dict[str, float] | None = None,
) -> TrainHistory:
    """Minimise ``loss_fn(model)`` over ``model.parameters()`` with Adam for ``steps`` steps in total.

    Args:
        model: the trainable module (e.g. :class:`~anticipatory.lfd.trainable.TrainableProMP`).
        loss_fn: ``model -> (total (), {name: part ()})``.
        steps: total number of steps (a resumed run does the remaining ones).
        lr: Adam learning rate.
        checkpoint: a file to resume from / save to (atomically), or None.
        checkpoint_every: save every this many steps (and at the end).
        progress: tqdm progress bar.
        callback: ``callback(step, loss)`` after each step.
        lr_scale: ``{parameter name: factor}``: those parameters get the learning rate ``lr · factor``
            (Adam's steps are ``≈ lr`` in the parameter's units, so a parameter in metres and one in
            millimetres need rates 1000× apart; ``lfd-train finetune`` scales the ProMP means by the
            weights' spread).

    Returns:
        :class:`TrainHistory` (the full history, including steps before a resume).
    """
    if not isinstance(steps, int) or steps < 0:
        raise ValueError(f"steps must be a non-negative int, got {steps!r}")
    if not (lr > 0 and math.isfinite(lr)):
        raise ValueError(f"lr must be a positive finite float, got {lr!r}")
    if not isinstance(checkpoint_every, int) or checkpoint_every < 1:
        raise ValueError(f"checkpoint_every must be a positive int, got {checkpoint_every!r}")
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    if not named:
        raise ValueError("model has no trainable parameters (wrap it with anticipatory.lfd.trainable first)")
    scale = dict(lr_scale or {})
    unknown = set(scale) - {n for n, _ in named}
    if unknown or not all(isinstance(v, (int, float)) and v > 0 and math.isfinite(v) for v in scale.values()):
        raise ValueError(f"lr_scale must map parameter names {[n for n, _ in named]} to positive floats, got {scale}")
    groups = [{"params": [p for n, p in named if n not in scale], "lr": lr}]
    groups += [{"params": [p for n, p in named if n == k], "lr": lr * float(v)} for k, v in sorted(scale.items())]
    opt = torch.optim.Adam([g for g in groups if g["params"]], lr=lr)
    hist = TrainHistory()
    path = Path(checkpoint) if checkpoint is not None else None
    if path is not None and path.exists():
        state = torch.load(path, weights_only=True)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        hist = TrainHistory.from_dict(state["history"])
        torch.set_rng_state(state["rng"])
    from tqdm.auto import tqdm

    bar = tqdm(total=steps, initial=min(hist.step, steps), disable=not progress, desc="train", leave=False)
    try:  # the bar is closed on every exit, so that an error message starts on its own line
        while hist.step < steps:
            opt.zero_grad()
            total, parts = loss_fn(model)
            value = float(total.detach())  # detach: no "tensor with requires_grad to scalar" warning
            if not math.isfinite(value):
                raise FloatingPointError(f"the loss is not finite at step {hist.step}: {value}")
            total.backward()
            opt.step()
            hist.step += 1
            hist.loss.append(value)
            for k, v in parts.items():
                hist.parts.setdefault(k, []).append(float(v.detach() if torch.is_tensor(v) else v))
            bar.update(1)
            bar.set_postfix(loss=f"{value:.4g}")
            if callback is not None:
                callback(hist.step, value)
            if path is not None and (hist.step % checkpoint_every == 0 or hist.step == steps):
                _save_checkpoint(path, model, opt, hist)
    finally:
        bar.close()
    return hist


# ----------------------------------------------------------------------------- losses
def track_reference(
    ref_pos: Tensor,
    controller: Controller | str = Controller.LQT,
    dt: float = 0.01,
    q_pos: float = 1e3,
    q_vel: float = 1.0,
    r: float = 1e-3,
    ref_vel: Tensor | None = None,
    x0: Tensor | None = None,
) -> Tensor:
    """Positions ``(T, D)`` that a controller executes when tracking ``ref_pos (T, D)``.

    The plant is a chain of double integrators (``x = [p, ṗ]``, control = acceleration, zero-order
    hold ``dt``) starting at ``x0`` (default: the reference's first point at rest). Cost
    ``Σ_t q_pos ‖p_t − p̂_t‖² + q_vel ‖ṗ_t − v̂_t‖² + r ‖u_t‖²`` (``v̂`` = ``ref_vel`` or finite
    differences of ``ref_pos``):

    - ``"lqt"``: batch LQT (Eqs. 2.6–2.7), closed form;
    - ``"esls"``: eSLS (Algorithm 4), the nominal closed-loop trajectory of its controller;
    - ``"ilqr"``: iLQR on the same problem with implicit differentiation of the KKT conditions
      (:func:`anticipatory.control.implicit.ilqr_differentiable`).

    All are differentiable in ``ref_pos``/``ref_vel``/``x0``.
    """
    ctrl = Controller.parse(controller)
    if ref_pos.dim() != 2 or ref_pos.shape[0] < 2:
        raise ValueError(f"ref_pos must be (T, D) with T >= 2, got {tuple(ref_pos.shape)}")
    T, Dm = ref_pos.shape
    dtp, dev = ref_pos.dtype, ref_pos.device
    A, B = double_integrator(Dm, dt, dtype=dtp, device=dev)
    if ref_vel is None:
        ref_vel = torch.cat([ref_pos[1:] - ref_pos[:-1], (ref_pos[-1:] - ref_pos[-2:-1])], 0) / dt
    xd = torch.cat([ref_pos, ref_vel], -1)  # (T, 2D)
    if x0 is None:
        x0 = torch.cat([ref_pos[0], torch.zeros_like(ref_pos[0])])
    qd = torch.cat([torch.full((Dm,), q_pos, dtype=dtp, device=dev), torch.full((Dm,), q_vel, dtype=dtp, device=dev)])
    if ctrl is Controller.LQT:
        from anticipatory.control.lqt import batch_lqt

        Q = torch.diag(qd.repeat(T - 1))
        R = r * torch.eye((T - 1) * Dm, dtype=dtp, device=dev)
        res = batch_lqt(A, B, x0, xd[1:], Q, R, horizon=T - 1)
        return res.x[:, :Dm]  # x_0 … x_{T−1}
    if ctrl is Controller.ESLS:
        from anticipatory.control.sls import esls

        Q = torch.diag(qd.repeat(T))
        R = r * torch.eye(T * Dm, dtype=dtp, device=dev)
        res = esls(A, B, Q, R, x_d=xd, horizon=T)
        # The controller u = K x + k (with memory) run in closed loop from x0 (control.feedback.FeedbackLaw).
        x_closed, _ = res.rollout(A, B, x0, horizon=T)  # (T, 2D)
        return x_closed[:, :Dm]
    from anticipatory.control.implicit import ilqr_differentiable

    Qd = torch.diag(qd)

    def f(x, u):
        return x @ A.T + u @ B.T

    steps = torch.arange(T - 1, device=dev)

    def lt(x, u, t):
        sel = (t[..., None] == steps).to(dtp)  # one-hot of t (vmap-safe indexing), (..., T-1)
        e = x - sel @ xd[:-1]
        return ((e @ Qd) * e).sum(-1) + r * (u**2).sum(-1)

    def lT(x):
        e = x - xd[-1]
        return ((e @ Qd) * e).sum(-1)

    sol = ilqr_differentiable(f, lt, lT, x0, torch.zeros(T - 1, Dm, dtype=dtp, device=dev), params=(xd,),
                              tol=1e-10, mu_init=0.0, mu_min=0.0)  # fmt: skip
    return sol.x[:, :Dm]


def viapoint_loss(traj: Tensor, phase: float, point: Tensor) -> Tensor:
    """``‖p(phase) − point‖²`` with ``p`` linearly interpolated in ``traj (T, D)`` at ``phase ∈ [0, 1]``."""
    if not 0.0 <= phase <= 1.0:
        raise ValueError(f"phase must lie in [0, 1], got {phase!r}")
    T = traj.shape[0]
    z = phase * (T - 1)
    i0 = min(int(math.floor(z)), T - 2)
    a = z - i0
    p = (1 - a) * traj[i0] + a * traj[i0 + 1]
    return ((p - point.to(traj)) ** 2).sum()


def box_loss(traj: Tensor, lower: Tensor | Sequence[float], upper: Tensor | Sequence[float]) -> Tensor:
    """``Σ_t ‖max(0, p_t − upper) + max(0, lower − p_t)‖²``: squared violation of a workspace box."""
    lo = torch.as_tensor(lower, dtype=traj.dtype, device=traj.device)
    hi = torch.as_tensor(upper, dtype=traj.dtype, device=traj.device)
    return (torch.relu(traj - hi) ** 2 + torch.relu(lo - traj) ** 2).sum()


def promp_kl(model: TrainableProMP, mean0: Tensor, cov0: Tensor, floor: float = 0.0) -> Tensor:
    """``KL(q ‖ p₀)`` of the model's moment-matched weight Gaussian ``q`` from the fitted ``p₀ = N(mean0, cov0)``
    (``floor``: the relative isotropic floor of :func:`anticipatory.lfd.trainable.gaussian_kl`, for a
    rank-deficient ``cov0`` fitted to fewer demonstrations than weights)."""
    m, C = model.weight_gaussian()
    return gaussian_kl(m, C, mean0, cov0, floor=floor)


def rollout_policy(policy: nn.Module, A: Tensor, B: Tensor, x0: Tensor, n_steps: int) -> tuple[Tensor, Tensor]:
    """Closed loop ``x_{t+1} = A x_t + B π(x_t)`` with the policy's mean action: ``x (n+1, nx)``, ``u (n, nu)``."""
    xs, us = [x0], []
    for _ in range(n_steps):
        u = policy.mean(xs[-1][None])[0]
        us.append(u)
        xs.append(A @ xs[-1] + B @ u)
    return torch.stack(xs), torch.stack(us)
