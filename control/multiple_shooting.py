"""Multiple-shooting iLQR / control-bounded DDP for nonlinear dynamics (issue 26, deliverable 1).

The single-shooting iLQR of :mod:`anticipatory.control.ilqr` rolls the nonlinear dynamics out step
by step in every line-search trial: ``T`` sequential calls of a torch function per trial, which on
a CPU is per-step Python and dispatch overhead. Here the decision variables are the states *and*
the controls of every node (multiple shooting, as Crocoddyl's FDDP; Mayne 1966, Giftthaler et al.
2018 "GNMS"), the iterate may violate the dynamics by the defects (gaps)
``d_t = f(x_t, u_t) − x_{t+1}``, and nothing nonlinear is sequential:

1. the dynamics, costs and their derivatives are evaluated at all ``N·T`` nodes in one batched call
   (:class:`~anticipatory.control.nodes.NodeEvaluator`);
2. the Riccati backward pass of the linearised problem with the defects,
   ``δx_{t+1} = A_t δx_t + B_t δu_t + d_t`` (value gradient ``v + V d_t`` at step ``t``), runs in a
   compiled kernel (:func:`anticipatory.control.compiled.riccati_backward` with ``gaps``), box QPs
   per step with bounds (Tassa et al. 2014);
3. a step ``α`` moves every node along the *linear* closed loop ``δu_t = α k_t + K_t δx_t``,
   ``δx_{t+1} = A_t δx_t + B_t δu_t + α d_t`` (compiled, :func:`~anticipatory.control.compiled.ms_forward`,
   which also returns the LQ model's predicted cost change), and the trial is evaluated at all
   nodes in one batched call — all step lengths but the first at once;
4. a trial is accepted on the ℓ1 merit ``φ = J + ν Σ_t ‖d_t‖₁`` by an Armijo test on its predicted
   decrease ``−m(α) + ν α ‖d‖₁`` (``m`` the LQ model's cost change; Nocedal & Wright 2006, §18.3:
   ``ν ≥ m(1) / (½‖d‖₁)`` makes the step a descent direction of the merit). A full step closes the
   linearised gaps, so the defects shrink quadratically; a feasible iterate is a plain iLQR step.

Regularisation schedule (Levenberg ``Q_uu + μI``), after Crocoddyl's FDDP: ``μ`` is divided by
``mu_factor`` after a step with ``α ≥ ½``, multiplied by it after a step with ``α ≤ 1/64`` or a
failed line search (or a non-positive-definite ``Q_uu``), and left alone in between, so a few
short steps do not ratchet it up for good (the single-shooting schedule's stall at ``μ = 1``).

Converged: the predicted change ``|m(1)|`` below ``tol`` with every defect below ``gap_tol``, or an
accepted step that changed the merit by less than ``rtol·|φ|`` with the defects below ``gap_tol``.
The returned ``x`` is the final iterate: a trajectory of the dynamics up to ``ILQRResult.defect``.
Needs numba (the ``fast`` extra) and CPU tensors; until the kernels are compiled (a first call after an
install, :func:`anticipatory.control.compiled.ready`) the same recursions run in torch, step by step.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from anticipatory.control import compiled
from anticipatory.control.backward_pass import sequential_backward
from anticipatory.control.ilqr_result import ILQRResult
from anticipatory.control.nodes import NodeEvaluator

__all__ = ["solve_multiple_shooting"]


def _np(v: Tensor):
    return v.detach().contiguous().numpy()


def _side_start(side, lo, hi):
    if side is None or lo is None:
        return None
    return torch.where(side < 0, lo, torch.where(side > 0, hi, torch.zeros_like(lo)))


def _trial(fwd_args, alpha: Tensor, cost_np, lo_np, hi_np):
    """Linear multiple-shooting steps for ``alpha (S, N)``: x (S,N,T+1,n), u (S,N,T,m), model (S,N)."""
    if not isinstance(fwd_args[0], Tensor):
        xs, us, model = compiled.ms_forward(*fwd_args, _np(alpha), *cost_np, lo_np, hi_np)
        return torch.from_numpy(xs), torch.from_numpy(us), torch.from_numpy(model)
    return _ms_forward_torch(*fwd_args, alpha, *cost_np, lo_np, hi_np)


def _ms_forward_torch(A, B, x, u, K, k, gaps, alpha, lx, lu, lxx, lux, luu, vT, VT, lo=None, hi=None):
    """:func:`anticipatory.control.compiled.ms_forward` in torch, one step at a time (the path of a
    first call while the kernels compile). Shapes as there; returns tensors."""
    S, N = alpha.shape
    T = u.shape[1]
    a = alpha.unsqueeze(-1)  # (S, N, 1)
    dx = x.new_zeros(S, N, x.shape[-1])
    q = x.new_zeros(S, N)
    xs, us = [x[:, 0].expand(S, *x[:, 0].shape)], []

    def mv(M, v):  # (N, r, c) @ (S, N, c) -> (S, N, r)
        return (M @ v.unsqueeze(-1)).squeeze(-1)

    for t in range(T):
        du = a * k[:, t] + mv(K[:, t], dx)
        if lo is not None:
            du = torch.minimum(torch.maximum(u[:, t] + du, lo[:, t]), hi[:, t]) - u[:, t]
        q = q + (lx[:, t] * dx).sum(-1) + (lu[:, t] * du).sum(-1) + 0.5 * (dx * mv(lxx[:, t], dx)).sum(-1) \
            + (du * mv(lux[:, t], dx)).sum(-1) + 0.5 * (du * mv(luu[:, t], du)).sum(-1)
        us.append(u[:, t] + du)
        dx = mv(A[:, t], dx) + mv(B[:, t], du) + a * gaps[:, t]
        xs.append(x[:, t + 1] + dx)
    q = q + (vT * dx).sum(-1) + 0.5 * (dx * mv(VT, dx)).sum(-1)
    return torch.stack(xs, 2), torch.stack(us, 2), q


def _evaluate(nodes: NodeEvaluator, xs: Tensor, us: Tensor, nu: Tensor):
    """Defects (S,N,T,n), costs (S,N) and ℓ1 merits (S,N) of trial iterates, in one batched call."""
    fv, lv, lTv = nodes.values(xs, us)
    g = fv - xs[..., 1:, :]
    Jv = lv.sum(-1) + lTv
    return g, Jv, Jv + nu * g.abs().sum((-1, -2))


def solve_multiple_shooting(
    nodes: NodeEvaluator,
    x0: Tensor,
    u: Tensor,
    bounds: tuple[Tensor, Tensor] | None = None,
    x_init: Tensor | None = None,
    max_iter: int = 100,
    tol: float = 1e-6,
    rtol: float = 1e-8,
    mu_init: float = 1e-6,
    mu_min: float = 1e-9,
    mu_max: float = 1e10,
    mu_factor: float = 10.0,
    armijo: float = 1e-4,
    max_line_search: int = 12,
    gap_tol: float = 1e-8,
    use_compiled: bool = True,
):
    """Solve ``N`` OCPs by multiple-shooting iLQR (see the module docstring).

    Args:
        nodes: the problem's callables.
        x0: ``(N, n)``; u: ``(N, T, m)`` initial controls (clamped into the bounds).
        bounds: ``(lo, hi)`` each ``(N, T, m)``, or None.
        x_init: ``(N, T+1, n)`` initial states (its first state is replaced by ``x0``), or None: every
            node starts at ``x0`` (Crocoddyl's default; the first iterations close the gaps).
        max_iter, tol, rtol, mu_*, armijo, max_line_search: as :func:`anticipatory.control.ilqr.ilqr`.
        gap_tol: largest defect ``‖d_t‖_∞`` of a converged iterate.
        use_compiled: the compiled kernels (else the torch recursions, step by step: what a first
            call after an install runs while the kernels compile).

    Returns:
        :class:`~anticipatory.control.ilqr.ILQRResult` with ``defect (N,)``, the largest defect of
        the returned iterate; ``history`` records also carry ``"defect"``.
    """

    N, T, m = u.shape
    n = x0.shape[-1]
    dev, dt = x0.device, x0.dtype
    if bounds is not None:
        u = torch.minimum(torch.maximum(u, bounds[0]), bounds[1])
    if x_init is None:
        x = x0.unsqueeze(1).expand(N, T + 1, n).clone()
    else:
        x = x_init.clone()
        x[:, 0] = x0
    d = nodes.derivatives(x, u)
    gaps = d.f - x[:, 1:]
    J = d.l.sum(-1) + d.lT
    if not bool(torch.isfinite(J).all()) or not bool(torch.isfinite(gaps).all()):
        raise ValueError("the cost or the dynamics of the initial guess is not finite; check x0, u_init, the callables")
    # Full-size results; the iterations run on the compacted batch of the problems still active
    # (``ids``), so a finished problem costs nothing in later iterations.
    out = {"x": x.clone(), "u": u.clone(), "K": u.new_zeros(N, T, m, n), "k": torch.zeros_like(u), "J": J.clone(),
           "conv": torch.zeros(N, dtype=torch.bool, device=dev), "n_f": torch.ones(N, dtype=torch.long, device=dev),
           "n_j": torch.ones(N, dtype=torch.long, device=dev), "mu": torch.full((N,), mu_init, dtype=dt, device=dev),
           "defect": gaps.abs().amax((-1, -2)), "side": None}  # fmt: skip
    ids = torch.arange(N, device=dev)
    mu = out["mu"].clone()
    mu_bump = max(mu_min, 1e-8)
    nu = torch.zeros(N, dtype=dt, device=dev)  # ℓ1 merit penalty
    n_f, n_j = out["n_f"].clone(), out["n_j"].clone()
    small_step = torch.zeros(N, dtype=torch.bool, device=dev)
    history = [{"cost": J.clone(), "mu": mu.clone(), "alpha": torch.full((N,), math.nan, dtype=dt, device=dev),
                "defect": out["defect"].clone()}]  # fmt: skip
    alphas = 0.5 ** torch.arange(max_line_search, dtype=dt, device=dev)
    side = None
    Kn = kn = None
    iterations = 0

    def finish(rows: Tensor, conv: Tensor | None) -> None:
        """Write the local rows ``rows`` (bool over the compact batch) back to the full results."""
        g = ids[rows]
        out["x"][g], out["u"][g], out["J"][g], out["mu"][g] = x[rows], u[rows], J[rows], mu[rows]
        out["n_f"][g], out["n_j"][g] = n_f[rows], n_j[rows]
        out["defect"][g] = gaps[rows].abs().amax((-1, -2))
        if Kn is not None:
            out["K"][g], out["k"][g] = Kn[rows], kn[rows]
        if conv is not None:
            out["conv"][g] = conv[rows]
        if side is not None:
            if out["side"] is None:
                out["side"] = torch.zeros(N, T, m, dtype=side.dtype, device=dev)
            out["side"][g] = side[rows]

    it = 0
    while True:
        Nl = ids.shape[0]
        bl = None if bounds is None else (bounds[0][ids], bounds[1][ids])
        lo = hi = None
        if bl is not None:
            lo, hi = bl[0] - u, bl[1] - u
        conv = _np if use_compiled else (lambda v: v)
        A, B = conv(d.A), conv(d.B)
        cost_np = [conv(v) for v in (d.lx, d.lu, d.lxx, d.lux, d.luu, d.vT, d.VT)]
        gaps_np = conv(gaps)
        active = torch.ones(Nl, dtype=torch.bool, device=dev)
        while True:  # backward pass; raise μ where Q_uu + μI is not positive definite
            warm = _side_start(side, lo, hi)
            if use_compiled:
                extra = [None if v is None else _np(v) for v in (lo, hi, warm)]
                Kn, kn, _, _, ok, side_n = compiled.riccati_backward(A, B, *cost_np[:5], cost_np[5], cost_np[6],
                                                                     _np(mu), *extra, gaps=gaps_np)  # fmt: skip
                Kn, kn, ok = torch.from_numpy(Kn), torch.from_numpy(kn), torch.from_numpy(ok)
            else:
                Kn, kn, _, _, ok, side_n = sequential_backward(d.A, d.B, d.lx, d.lu, d.lxx, d.lux, d.luu, d.vT, d.VT,
                                                                mu, lo, hi, side, warm, gaps=gaps)  # fmt: skip
            bad = active & ~ok
            if not bool(bad.any()):
                break
            mu = torch.where(bad, torch.clamp(mu * mu_factor, min=mu_bump), mu)
            active = active & ~(bad & (mu > mu_max))  # regularisation ceiling: stop (not converged)
            mu = torch.clamp(mu, max=mu_max)
            if not bool(active.any()):
                break
        side = None if side_n is None else (torch.from_numpy(side_n) if use_compiled else side_n)
        lo_np = None if bl is None else conv(bl[0])
        hi_np = None if bl is None else conv(bl[1])
        fwd_args = (A, B, conv(x), conv(u), conv(Kn), conv(kn), gaps_np)
        xs1, us1, model1 = _trial(fwd_args, torch.ones(1, Nl, dtype=dt), cost_np, lo_np, hi_np)
        feasible = gaps.abs().amax((-1, -2)) <= gap_tol
        newly = active & feasible & ((model1[0].abs() < tol) | small_step)
        active = active & ~newly
        if not bool(active.all()) or it == max_iter:
            finish(~active if it < max_iter else torch.ones_like(active), newly)
        if not bool(active.any()) or it == max_iter:
            break
        if not bool(active.all()):  # compact to the active problems and redo their backward pass
            ids, x, u, J, gaps, mu, nu, small_step, n_f, n_j = (
                v[active] for v in (ids, x, u, J, gaps, mu, nu, small_step, n_f, n_j))
            side = None if side is None else side[active]
            for name in d.__slots__:
                setattr(d, name, getattr(d, name)[active])
            continue
        iterations = it + 1
        gap1 = gaps.abs().sum((-1, -2))  # ‖d‖₁ (Nl,)
        need = torch.where(gap1 > 0, model1[0] / (0.5 * gap1).clamp_min(1e-300), torch.zeros_like(gap1))
        nu = torch.maximum(nu, need)
        phi0 = J + nu * gap1
        searching = active.clone()
        x_new, u_new, J_new, gaps_new = x, u, J, gaps
        alpha_acc = torch.full((Nl,), math.nan, dtype=dt, device=dev)
        for chunk in (alphas[:1], alphas[1:]):
            if chunk.numel() == 0:
                break
            S = chunk.shape[0]
            a2 = chunk[:, None].expand(S, Nl)
            if S == 1:
                xs, us, model = xs1, us1, model1
            else:
                xs, us, model = _trial(fwd_args, a2, cost_np, lo_np, hi_np)
            g, Jc, phic = _evaluate(nodes, xs, us, nu)
            n_f = n_f + searching.long() * S
            pred = -model + nu * a2 * gap1  # predicted merit decrease (S, Nl)
            acc = searching & torch.isfinite(phic) & (phi0 - phic >= armijo * pred) & (pred >= 0)
            any_acc, first = acc.any(0), acc.to(torch.int8).argmax(0)
            if bool(any_acc.any()):
                if S == 1 and bool(any_acc.all()):
                    x_new, u_new, gaps_new, J_new, phi_new = xs[0], us[0], g[0], Jc[0], phic[0]
                else:
                    idx = first.reshape(1, Nl, 1, 1)
                    sel = any_acc[:, None, None]
                    x_new = torch.where(sel, xs.gather(0, idx.expand(1, Nl, T + 1, n)).squeeze(0), x_new)
                    u_new = torch.where(sel, us.gather(0, idx.expand(1, Nl, T, m)).squeeze(0), u_new)
                    gaps_new = torch.where(sel, g.gather(0, idx.expand(1, Nl, T, n)).squeeze(0), gaps_new)
                    J_new = torch.where(any_acc, Jc.gather(0, first[None]).squeeze(0), J_new)
                    phi_new = phic.gather(0, first[None]).squeeze(0)
                small_step = torch.where(any_acc, (phi0 - phi_new).abs() <= rtol * phi0.abs(), small_step)
                alpha_acc = torch.where(any_acc, chunk[first], alpha_acc)
                searching = searching & ~any_acc
            if not bool(searching.any()):
                break
        took = active & ~searching
        failed = active & searching
        x, u, J, gaps = x_new, u_new, J_new, gaps_new
        # Regularisation (FDDP-like): relax after long steps, stiffen after tiny steps or failure.
        mu = torch.where(took & (alpha_acc >= 0.5), torch.clamp(mu / mu_factor, min=mu_min), mu)
        stiff = failed | (took & (alpha_acc <= 1.0 / 64))
        mu = torch.where(stiff, torch.clamp(mu * mu_factor, min=mu_bump), mu)
        stop = failed & (mu > mu_max)  # regularisation ceiling: stop (not converged)
        mu = torch.clamp(mu, max=mu_max)
        small_step = small_step & took
        if bool(took.any()):
            if bool(took.all()):
                d = nodes.derivatives(x, u)
            else:  # only the problems that moved
                d_t = nodes.derivatives(x[took], u[took])
                for name in d.__slots__:
                    v = getattr(d, name).clone()
                    v[took] = getattr(d_t, name)
                    setattr(d, name, v)
            n_j = n_j + took.long()
            gaps = d.f - x[:, 1:]
            J = d.l.sum(-1) + d.lT
        if bool(stop.any()):
            finish(stop, torch.zeros_like(stop))
        full = {key: history[-1][key].clone() for key in ("cost", "mu", "alpha", "defect")}
        full["cost"][ids], full["mu"][ids], full["alpha"][ids] = J, mu, alpha_acc
        full["defect"][ids] = gaps.abs().amax((-1, -2))
        history.append(full)
        it += 1
        keep = ~stop
        if not bool(keep.all()):  # compact: drop the problems that stopped
            ids, x, u, J, gaps, mu, nu, small_step = (v[keep] for v in (ids, x, u, J, gaps, mu, nu, small_step))
            n_f, n_j = n_f[keep], n_j[keep]
            side = None if side is None else side[keep]
            for name in d.__slots__:
                setattr(d, name, getattr(d, name)[keep])
            if ids.numel() == 0:
                break
    x, u, J = out["x"], out["u"], out["J"]
    K, k, converged, n_f, n_j, mu, side = (out[key] for key in ("K", "k", "conv", "n_f", "n_j", "mu", "side"))
    res = ILQRResult(x=x, u=u, K=K, k=k, cost=J, converged=converged, iterations=iterations, n_f=n_f, n_j=n_j,
                     history=history, recursion="compiled" if use_compiled else "sequential")  # fmt: skip
    res.defect = out["defect"]
    res.final_mu = mu
    res.last_side = side
    return res
