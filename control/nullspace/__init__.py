"""Nullspace methods in planning and control (thesis Chapter 5, Appendix A.2 and A.4).

Contents
--------
- :func:`pinv`, :func:`nullspace`: pseudoinverse and nullspace projector by SVD, with optional
  damping (A.4–A.8, 5.8); batched over leading dimensions and differentiable (a custom backward
  that is valid for rank-deficient matrices of locally constant rank, see :class:`_PinvSVD`).
- :func:`task_priority_step`: task-priority inverse kinematics step (5.5) and its recursive K-task
  form (5.6) with the augmented nullspace recursion.
- :func:`hierarchical_ik`: constrained Gauss–Newton with the quadratic-penalty merit function and
  the line search (5.7).
- :func:`nullspace_lqt`: K-level hierarchical batch LQT (5.10–5.13): every level is optimised in
  the nullspace of all higher-priority state costs, so that their values are unchanged
  (Definition 1).
- :func:`nullspace_sls`: nullspace SLS feedback controller (5.14–5.17) on top of an eSLS primary
  controller.
- :func:`bilevel_hierarchical_ilqr`: bilevel hierarchical iLQR (5.19–5.26) with the merit
  function of Section 5.5; in the quadratic case one full step is the closed form (5.27–5.29).

Conventions
-----------
Shapes are batch first. Stacked trajectories follow Section 2.2.1: ``x = Sx x0 + Su u`` with
``Sx (*B, N, nx)`` and ``Su (*B, N, M)`` (``N = T nx`` stacked states, ``M = T nu`` stacked
controls) for the LQT functions; the SLS functions use the square ``Sx = (I - Z A_d)^-1`` of (4.4)
(``Sx (*B, N, N)``). Everything is float64-friendly and follows the inputs' dtype/device.

Sign convention: the thesis writes ``δx_i = f_i(q_k) - x_i`` in (5.4) but then uses ``δq = J^† δx``
(5.5), which steps *away* from the target. We use the consistent reading ``δx_i = x_i - f_i(q_k)``
(the linearised constraint ``f_i(q_k) + J_i δq = x_i``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from anticipatory.control.sls import feedback_from_responses, sls_feedback, trailing_solve
from anticipatory.control.validation import check_tensor

__all__ = [
    "pinv",
    "nullspace",
    "TaskPriorityStep",
    "task_priority_step",
    "HierarchicalIKResult",
    "hierarchical_ik",
    "NullspaceLQTResult",
    "nullspace_lqt",
    "NullspaceSLSResult",
    "nullspace_sls",
    "BilevelILQRResult",
    "Merit",
    "bilevel_hierarchical_ilqr",
]


# ----------------------------------------------------------------------------------------------
# validation helpers
# ----------------------------------------------------------------------------------------------



def _check_tensor(x: object, name: str, min_ndim: int = 0) -> torch.Tensor:
    return check_tensor(name, x, min_ndim)


def _check_nonneg(value: float, name: str) -> float:
    if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite non-negative float, got {value!r}")
    return float(value)


def _check_psd(Q: torch.Tensor, name: str, tol: float = 1e-9) -> None:
    if Q.shape[-1] != Q.shape[-2]:
        raise ValueError(f"{name} must be square (..., n, n), got shape {tuple(Q.shape)}")
    Qd = Q.detach()
    if not torch.allclose(Qd, Qd.mT, atol=1e-10 * (1.0 + float(Qd.abs().max()))):
        raise ValueError(f"{name} must be symmetric")
    ev = torch.linalg.eigvalsh(0.5 * (Qd + Qd.mT))
    scale = 1.0 + float(ev.abs().max())
    if bool((ev < -tol * scale).any()):
        raise ValueError(f"{name} must be positive semi-definite (min eigenvalue {float(ev.min()):.3e})")


def _check_pd(R: torch.Tensor, name: str) -> None:
    _check_psd(R, name)
    ev = torch.linalg.eigvalsh(0.5 * (R.detach() + R.detach().mT))
    if bool((ev <= 0).any()):
        raise ValueError(f"{name} must be positive definite (min eigenvalue {float(ev.min()):.3e})")


# ----------------------------------------------------------------------------------------------
# pseudoinverse and nullspace (A.4–A.8, 5.8)
# ----------------------------------------------------------------------------------------------


_MAX_PENALTY = 1e12


def _default_rtol(J: torch.Tensor) -> float:
    return max(J.shape[-2], J.shape[-1]) * torch.finfo(J.dtype).eps


class _PinvSVD(torch.autograd.Function):
    """SVD pseudoinverse (A.5) / damped pseudoinverse (A.7) with a rank-robust backward.

    torch's SVD backward divides by differences of singular values and is undefined for the
    repeated zero singular values of the rank-deficient matrices this chapter works with
    (e.g. ``Q⁽¹⁾ Su`` with a sparse ``Q⁽¹⁾``). We therefore differentiate the closed forms instead:

    - undamped, rank locally constant: the Golub–Pereyra derivative
      ``dX = -X dJ X + X Xᵀ dJᵀ (I - J X) + (I - X J) dJᵀ Xᵀ X`` with ``X = J^†``;
    - damped: ``X = (JᵀJ + λI)^-1 Jᵀ`` (5.8), which is smooth in ``J``; its derivative is
      ``dX = M^-1 dJᵀ - M^-1 (dJᵀ J + Jᵀ dJ) X`` with ``M = JᵀJ + λI``.

    The backward is written with differentiable torch operations, so double backward works.
    """

    @staticmethod
    def forward(ctx, J: torch.Tensor, damping: float, rtol: float) -> torch.Tensor:  # type: ignore[override]
        # Eq. (A.4): J = U Σ Vᵀ (reduced SVD; the zero block is cut by the rank tolerance)
        U, S, Vh = torch.linalg.svd(J, full_matrices=False)  # (*B,m,k), (*B,k), (*B,k,n)
        smax = S.amax(dim=-1, keepdim=True)  # (*B, 1)
        keep = S > rtol * smax  # non-zero singular values Σ_1
        if damping > 0.0:
            # Eq. (A.7): Σ_1^‡ = Σ_1 (Σ_1² + λ I)^-1 (zero singular values give 0 as well)
            s_inv = torch.where(keep, S / (S * S + damping), torch.zeros_like(S))
        else:
            # Eq. (A.5): Σ_1^-1 on the non-zero singular values
            s_inv = torch.where(keep, 1.0 / torch.where(keep, S, torch.ones_like(S)), torch.zeros_like(S))
        X = Vh.mT @ (s_inv.unsqueeze(-1) * U.mT)  # (*B, n, m) = V_1 Σ_1^† U_1ᵀ
        ctx.damping = damping
        ctx.save_for_backward(J, X)
        return X

    @staticmethod
    def backward(ctx, G: torch.Tensor):  # type: ignore[override]
        J, X = ctx.saved_tensors  # J (*B, m, n), X (*B, n, m), G (*B, n, m)
        lam = ctx.damping
        if lam > 0.0:
            n = J.shape[-1]
            eye = torch.eye(n, dtype=J.dtype, device=J.device)
            M = J.mT @ J + lam * eye  # (*B, n, n), symmetric positive definite
            MiG = torch.linalg.solve(M, G)  # (*B, n, m) = M^-1 G
            grad = MiG.mT - J @ X @ MiG.mT - J @ MiG @ X.mT
        else:
            m, n = J.shape[-2], J.shape[-1]
            Im = torch.eye(m, dtype=J.dtype, device=J.device)
            In = torch.eye(n, dtype=J.dtype, device=J.device)
            grad = -X.mT @ G @ X.mT + (Im - J @ X) @ G.mT @ X @ X.mT + X.mT @ X @ G.mT @ (In - X @ J)
        return grad, None, None


def pinv(J: torch.Tensor, damping: float = 0.0, rtol: float | None = None) -> torch.Tensor:
    """Moore–Penrose pseudoinverse by SVD, optionally damped.

    Eq. (A.5) ``J^† = V_1 Σ_1^-1 U_1ᵀ`` (undamped) and Eq. (A.7)/(5.8)
    ``J^‡ = V_1 Σ_1 (Σ_1² + λ I)^-1 U_1ᵀ = Jᵀ (J Jᵀ + λ I)^-1`` (damped).

    Args:
        J: ``(*B, m, n)`` matrices.
        damping: damping factor ``λ ≥ 0`` of (5.8).
        rtol: singular values ``≤ rtol · σ_max`` count as zero (default ``max(m, n) · eps``).

    Returns:
        ``(*B, n, m)``. Differentiable (valid where the rank is locally constant when ``λ = 0``).
    """
    J = _check_tensor(J, "J", min_ndim=2)
    damping = _check_nonneg(damping, "damping")
    rtol = _default_rtol(J) if rtol is None else _check_nonneg(rtol, "rtol")
    if J.shape[-1] == 0 or J.shape[-2] == 0:
        return J.new_zeros(*J.shape[:-2], J.shape[-1], J.shape[-2])
    return _PinvSVD.apply(J, damping, rtol)


def _nullspace_from_pinv(J: torch.Tensor, Jp: torch.Tensor) -> torch.Tensor:
    eye = torch.eye(J.shape[-1], dtype=J.dtype, device=J.device)
    return eye - Jp @ J


def nullspace(J: torch.Tensor, damping: float = 0.0, rtol: float | None = None) -> torch.Tensor:
    """Nullspace projector ``N = I - J^† J``.

    Undamped this is Eq. (A.6) ``N = V_2 V_2ᵀ``; damped it is Eq. (A.8)
    ``N = V_2 V_2ᵀ + V_1 (I - Σ_1^‡ Σ_1) V_1ᵀ`` (identical to ``I - J^‡ J``), which is no longer an
    exact projector (the second term is the damping error).

    Args:
        J: ``(*B, m, n)``.
        damping, rtol: as in :func:`pinv`.

    Returns:
        ``(*B, n, n)``, symmetric. Differentiable like :func:`pinv`.
    """
    Jp = pinv(J, damping=damping, rtol=rtol)
    return _nullspace_from_pinv(J, Jp)


# ----------------------------------------------------------------------------------------------
# task-priority inverse kinematics (5.5–5.7)
# ----------------------------------------------------------------------------------------------


@dataclass
class TaskPriorityStep:
    """Result of :func:`task_priority_step`.

    Attributes:
        dq: ``(*B, n)`` the joint step after all K tasks.
        dq_levels: list of K ``(*B, n)`` partial steps ``δq_1 .. δq_K`` (5.6).
        N: ``(*B, n, n)`` the augmented nullspace projector ``N_K^A`` of all tasks.
    """

    dq: torch.Tensor
    dq_levels: list[torch.Tensor]
    N: torch.Tensor


def task_priority_step(
    jacobians: Sequence[torch.Tensor],
    errors: Sequence[torch.Tensor],
    damping: float = 0.0,
    rtol: float | None = None,
) -> TaskPriorityStep:
    """One task-priority step for K prioritised tasks (task 1 highest).

    Recursion (5.6), written with consistent indices (the thesis's typesetting shifts them by one):
    with ``δq_0 = 0``, ``N_0^A = I``,

        ``δq_i = δq_{i-1} + (J_i N_{i-1}^A)^† (δx_i - J_i δq_{i-1})``,
        ``N_i^A = N_{i-1}^A - (J_i N_{i-1}^A)^† (J_i N_{i-1}^A)``.

    For K = 2 this is Eq. (5.5). ``δx_i = x_i - f_i(q_k)`` (see the module note on signs).

    Args:
        jacobians: K tensors ``J_i (*B, m_i, n)`` (same batch shape and ``n``).
        errors: K tensors ``δx_i (*B, m_i)``.
        damping: damping ``λ`` of the pseudoinverses (5.8).
        rtol: rank tolerance of :func:`pinv`.

    Returns:
        :class:`TaskPriorityStep`. Differentiable w.r.t. the Jacobians and errors.
    """
    if len(jacobians) == 0 or len(jacobians) != len(errors):
        raise ValueError(
            f"jacobians and errors must be non-empty sequences of equal length, got {len(jacobians)} and {len(errors)}"
        )
    Js = [_check_tensor(J, f"jacobians[{i}]", 2) for i, J in enumerate(jacobians)]
    es = [_check_tensor(e, f"errors[{i}]", 1) for i, e in enumerate(errors)]
    n = Js[0].shape[-1]
    batch = Js[0].shape[:-2]
    for i, (J, e) in enumerate(zip(Js, es)):
        if J.shape[-1] != n or J.shape[:-2] != batch:
            raise ValueError(
                f"jacobians[{i}] must have shape (*B, m_{i}, {n}) with B={tuple(batch)}, got {tuple(J.shape)}"
            )
        if e.shape != J.shape[:-1]:
            raise ValueError(f"errors[{i}] must have shape {tuple(J.shape[:-1])}, got {tuple(e.shape)}")
    N = torch.eye(n, dtype=Js[0].dtype, device=Js[0].device).expand(*batch, n, n)
    dq = Js[0].new_zeros(*batch, n)
    levels = []
    for J, e in zip(Js, es):
        JN = J @ N  # (*B, m_i, n)
        JNp = pinv(JN, damping=damping, rtol=rtol)  # (*B, n, m_i)
        dq = dq + (JNp @ (e - (J @ dq.unsqueeze(-1)).squeeze(-1)).unsqueeze(-1)).squeeze(-1)  # (5.6)
        N = N - JNp @ JN  # augmented nullspace recursion
        levels.append(dq)
    return TaskPriorityStep(dq=dq, dq_levels=levels, N=N)


def _value_and_jacobian(
    f: Callable[[torch.Tensor], torch.Tensor], q: torch.Tensor, name: str = "f"
) -> tuple[torch.Tensor, torch.Tensor]:
    """``f(q) (*B, m)`` and its per-sample Jacobian ``(*B, m, n)`` (f must act sample-wise)."""

    n_batch = q.shape[:-1].numel()

    def summed(qq: torch.Tensor):
        out = f(qq)
        if not isinstance(out, torch.Tensor) or out.ndim == 0 or out.shape[:-1] != qq.shape[:-1]:
            shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            raise ValueError(f"{name} must return shape (*B, m) with B={tuple(qq.shape[:-1])}, got {shape}")
        return out.reshape(n_batch, out.shape[-1]).sum(0), out

    Jt, out = torch.func.jacrev(summed, has_aux=True)(q)  # (m, *B, n), (*B, m)
    return out, Jt.movedim(0, -2)


@dataclass
class HierarchicalIKResult:
    """Result of :func:`hierarchical_ik`.

    Attributes:
        q: ``(*B, n)`` final configuration.
        errors: list of K ``(*B,)`` final task errors ``‖f_i(q) - x_i‖``.
        converged: ``(*B,)`` bool, step norm below ``tol``.
        iterations: number of Gauss–Newton iterations run.
        n_f: task-function evaluations (batched calls); n_j: Jacobian evaluations.
        rho: ``(*B,)`` final penalty weight of the merit function.
        history: per iteration the ``(*B,)`` merit values.
    """

    q: torch.Tensor
    errors: list[torch.Tensor]
    converged: torch.Tensor
    iterations: int
    n_f: int
    n_j: int
    rho: torch.Tensor
    history: list[torch.Tensor] = field(default_factory=list)


def hierarchical_ik(
    tasks: Sequence[Callable[[torch.Tensor], torch.Tensor]],
    targets: Sequence[torch.Tensor],
    q0: torch.Tensor,
    damping: float = 0.0,
    rho0: float = 1.0,
    max_iter: int = 100,
    tol: float = 1e-10,
    max_line_search: int = 30,
) -> HierarchicalIKResult:
    """Hierarchical inverse kinematics by constrained Gauss–Newton (5.3–5.7).

    Each iteration computes the task-priority step (5.6) and performs a backtracking line search
    on the quadratic-penalty merit function. For K tasks we use the natural extension of the
    thesis's ``M = ‖f_2 - x_2‖² + ρ ‖f_1 - x_1‖²``:

        ``M(q) = Σ_i ρ^(K-i) ‖f_i(q) - x_i‖²``

    and accept ``α`` when (5.7) ``M(q + α δq) ≤ M(q)`` holds. ρ follows the augmented-Lagrangian
    heuristic of Algorithm 3: multiplied by 10 when the higher-priority violation did not decrease,
    and also when no step size passes the line search.

    Args:
        tasks: K callables ``f_i: (*B, n) -> (*B, m_i)`` acting sample-wise (task 1 highest).
        targets: K tensors ``x_i`` broadcastable to ``(*B, m_i)``.
        q0: ``(*B, n)`` initial configuration.
        damping: pseudoinverse damping (5.8).
        rho0: initial penalty weight (> 0).
        max_iter, tol, max_line_search: stopping parameters (``tol`` on ``‖α δq‖_∞``).

    Returns:
        :class:`HierarchicalIKResult`.
    """
    if len(tasks) == 0 or len(tasks) != len(targets):
        raise ValueError(f"tasks and targets must be non-empty and of equal length, got {len(tasks)}, {len(targets)}")
    q0 = _check_tensor(q0, "q0", 1)
    damping = _check_nonneg(damping, "damping")
    if not (isinstance(rho0, (int, float)) and rho0 > 0 and math.isfinite(rho0)):
        raise ValueError(f"rho0 must be a positive finite float, got {rho0!r}")
    if not (isinstance(max_iter, int) and max_iter >= 1):
        raise ValueError(f"max_iter must be a positive int, got {max_iter!r}")
    for i, f in enumerate(tasks):
        if not callable(f):
            raise TypeError(f"tasks[{i}] must be callable")
    K = len(tasks)
    batch = q0.shape[:-1]
    targets = [
        _check_tensor(torch.as_tensor(x, dtype=q0.dtype, device=q0.device), f"targets[{i}]")
        for i, x in enumerate(targets)
    ]
    q = q0.clone()
    rho = q0.new_full(batch, float(rho0))
    n_f = n_j = 0

    def residuals(qq: torch.Tensor) -> list[torch.Tensor]:
        out = []
        for i, (f, x) in enumerate(zip(tasks, targets)):
            r = f(qq) - x
            if r.shape[:-1] != batch:
                raise ValueError(f"tasks[{i}] must return shape (*B, m) with B={tuple(batch)}, got {tuple(r.shape)}")
            out.append(r)
        return out

    def merit(res: list[torch.Tensor], rho_: torch.Tensor) -> torch.Tensor:
        return sum(rho_ ** (K - 1 - i) * (r * r).sum(-1) for i, r in enumerate(res))

    def violation(res: list[torch.Tensor]) -> torch.Tensor:
        return sum((r * r).sum(-1) for r in res[:-1]) if K > 1 else q.new_zeros(batch)

    res = residuals(q)
    n_f += 1
    converged = torch.zeros(batch, dtype=torch.bool, device=q.device)
    history: list[torch.Tensor] = []
    it = 0
    while it < max_iter:
        it += 1
        Js, errs = [], []
        for i, (f, x) in enumerate(zip(tasks, targets)):
            val, J = _value_and_jacobian(f, q, f"tasks[{i}]")
            Js.append(J)
            errs.append(x - val)  # δx_i = x_i - f_i(q_k)
        n_j += 1
        dq = task_priority_step(Js, errs, damping=damping).dq
        dq = torch.where(converged.unsqueeze(-1), torch.zeros_like(dq), dq)
        m0 = merit(res, rho)
        v0 = violation(res)
        alpha = q.new_ones(batch)
        accepted = converged.clone()
        new_res = res
        for _ in range(max_line_search):
            trial = q + alpha.unsqueeze(-1) * dq
            tres = residuals(trial)
            n_f += 1
            ok = merit(tres, rho) <= m0  # Eq. (5.7)
            newly = ok & ~accepted
            if bool(newly.any()):
                q = torch.where(newly.unsqueeze(-1), trial, q)
                new_res = [torch.where(newly.unsqueeze(-1), t, r) for t, r in zip(tres, new_res)]
            accepted = accepted | ok
            if bool(accepted.all()):
                break
            alpha = torch.where(accepted, alpha, 0.5 * alpha)
        res = new_res
        step = (alpha.unsqueeze(-1) * dq).abs().amax(-1)
        failed = ~accepted
        # Algorithm 3's heuristic: ρ ← 10ρ when the constraint violation did not decrease
        worse = violation(res) > v0 * (1.0 + 1e-9) + 1e-300
        rho = torch.where((failed | worse) & ~converged, (10.0 * rho).clamp(max=_MAX_PENALTY), rho)
        converged = converged | (accepted & (step < tol))
        history.append(merit(res, rho).detach())
        if bool(converged.all()):
            break
    errors = [r.norm(dim=-1) for r in res]
    return HierarchicalIKResult(
        q=q, errors=errors, converged=converged, iterations=it, n_f=n_f, n_j=n_j, rho=rho, history=history
    )


# ----------------------------------------------------------------------------------------------
# nullspace LQT (5.10–5.13)
# ----------------------------------------------------------------------------------------------


def _quad(v: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
    """``vᵀ Q v`` for ``v (*B, n)``, ``Q (*B, n, n)`` -> ``(*B,)``."""
    return (v.unsqueeze(-2) @ Q @ v.unsqueeze(-1)).squeeze(-1).squeeze(-1)


@dataclass
class NullspaceLQTResult:
    """Result of :func:`nullspace_lqt`.

    Attributes:
        u: ``(*B, M)`` stacked control of the full hierarchy; x: ``(*B, N)`` stacked states.
        u_levels, x_levels: K tensors, the solution after levels ``1..k`` (``u_levels[0]`` is the
            primary batch-LQT solution ``u⁽¹⁾``).
        nullspaces: K-1 projectors ``(*B, M, M)``: ``nullspaces[k-1]`` is the augmented nullspace of
            ``[Q⁽¹⁾Su; ...; Q⁽ᵏ⁾Su]`` in which level ``k+1`` was optimised.
        state_costs: ``(*B, K)`` final ``‖x - μ⁽ᵏ⁾‖²_{Q⁽ᵏ⁾}`` of every level.
    """

    u: torch.Tensor
    x: torch.Tensor
    u_levels: list[torch.Tensor]
    x_levels: list[torch.Tensor]
    nullspaces: list[torch.Tensor]
    state_costs: torch.Tensor


def _check_lqt_inputs(Sx, Su, x0, Qs, mus, R, q_names=None, mu_names=None):
    Su = _check_tensor(Su, "Su", 2)
    Sx = _check_tensor(Sx, "Sx", 2)
    x0 = _check_tensor(x0, "x0", 1)
    N, M = Su.shape[-2], Su.shape[-1]
    if Sx.shape[-2] != N:
        raise ValueError(f"Sx must have {N} rows like Su, got shape {tuple(Sx.shape)}")
    if x0.shape[-1] != Sx.shape[-1]:
        raise ValueError(f"x0 must have last dimension {Sx.shape[-1]} (columns of Sx), got {tuple(x0.shape)}")
    R = _check_tensor(R, "R", 2)
    if R.shape[-2:] != (M, M):
        raise ValueError(f"R must have shape (*B, {M}, {M}), got {tuple(R.shape)}")
    _check_pd(R, "R")
    if len(Qs) == 0 or len(Qs) != len(mus):
        raise ValueError(f"Qs and mus must be non-empty lists of equal length, got {len(Qs)} and {len(mus)}")
    qn = q_names or [f"Qs[{k}]" for k in range(len(Qs))]
    mn = mu_names or [f"mus[{k}]" for k in range(len(mus))]
    Qs = [_check_tensor(Q, qn[k], 2) for k, Q in enumerate(Qs)]
    mus = [_check_tensor(mu, mn[k], 1) for k, mu in enumerate(mus)]
    for k, (Q, mu) in enumerate(zip(Qs, mus)):
        if Q.shape[-2:] != (N, N):
            raise ValueError(f"{qn[k]} must have shape (*B, {N}, {N}), got {tuple(Q.shape)}")
        _check_psd(Q, qn[k])
        if mu.shape[-1] != N:
            raise ValueError(f"{mn[k]} must have last dimension {N}, got {tuple(mu.shape)}")
    return Sx, Su, x0, Qs, mus, R


def nullspace_lqt(
    Sx: torch.Tensor,
    Su: torch.Tensor,
    x0: torch.Tensor,
    Qs: Sequence[torch.Tensor],
    mus: Sequence[torch.Tensor],
    R: torch.Tensor,
    damping: float = 0.0,
    rtol: float | None = None,
) -> NullspaceLQTResult:
    """Hierarchical batch LQT with nullspace structure (Section 5.2).

    Level 1 is the batch LQT (2.7) ``u⁽¹⁾ = (Suᵀ Q⁽¹⁾ Su + R)^-1 Suᵀ Q⁽¹⁾ (μ⁽¹⁾ - Sx x0)``.
    Level ``k ≥ 2`` adds ``δu = N y`` with ``N`` the nullspace of the augmented matrix
    ``[Q⁽¹⁾Su; ...; Q⁽ᵏ⁻¹⁾Su]`` (for K = 2, ``N = N_{Q⁽¹⁾Su}`` of (5.10); ``N_{Q Su} = N_{Q^{1/2} Su}``
    since ``Q`` is PSD) and ``y`` from (5.11), whose solution is Eq. (5.13):

        ``δu* = (N (Suᵀ Q⁽ᵏ⁾ Su + R) N)^† (Suᵀ Q⁽ᵏ⁾ (μ⁽ᵏ⁾ - x⁽ᵏ⁻¹⁾) - R u⁽ᵏ⁻¹⁾)``.

    So every state cost ``‖x - μ⁽ʲ⁾‖²_{Q⁽ʲ⁾}``, ``j < k``, is unchanged by level ``k``
    (Definition 1); only the control cost is traded. The augmented nullspace is the natural
    K-level extension of (5.11), in the same way as (5.6) extends (5.5).

    Args:
        Sx: ``(*B, N, nx)``; Su: ``(*B, N, M)`` transfer matrices (2.5); x0: ``(*B, nx)``.
        Qs: K PSD precisions ``(*B, N, N)`` (highest priority first; correlations allowed).
        mus: K stacked references ``(*B, N)``.
        R: ``(*B, M, M)`` positive-definite control precision (used at every level).
        damping, rtol: pseudoinverse/nullspace options (A.7–A.8).

    Returns:
        :class:`NullspaceLQTResult`. Differentiable w.r.t. all tensor inputs (references, precision
        values, x0).
    """
    Sx, Su, x0, Qs, mus, R = _check_lqt_inputs(Sx, Su, x0, Qs, mus, R)
    damping = _check_nonneg(damping, "damping")
    x_free = (Sx @ x0.unsqueeze(-1)).squeeze(-1)  # (*B, N)
    Q1, mu1 = Qs[0], mus[0]
    # Eq. (2.7): batch LQT of the primary task
    H1 = Su.mT @ Q1 @ Su + R  # (*B, M, M)
    g1 = (Su.mT @ (Q1 @ (mu1 - x_free).unsqueeze(-1))).squeeze(-1)  # (*B, M)
    u = torch.linalg.solve(H1, g1.unsqueeze(-1)).squeeze(-1)
    x = x_free + (Su @ u.unsqueeze(-1)).squeeze(-1)
    u_levels, x_levels, nulls = [u], [x], []
    A_aug = Q1 @ Su  # (*B, N, M) rows of the augmented "Jacobian" of the state costs
    for k in range(1, len(Qs)):
        Qk, muk = Qs[k], mus[k]
        N = nullspace(A_aug, damping=damping, rtol=rtol)  # (*B, M, M), Eq. (5.10)
        Hk = Su.mT @ Qk @ Su + R
        gk = (Su.mT @ (Qk @ (muk - x).unsqueeze(-1))).squeeze(-1) - (R @ u.unsqueeze(-1)).squeeze(-1)
        du = (pinv(N @ Hk @ N, damping=0.0, rtol=rtol) @ gk.unsqueeze(-1)).squeeze(-1)  # Eq. (5.13)
        u = u + du
        x = x + (Su @ du.unsqueeze(-1)).squeeze(-1)
        u_levels.append(u)
        x_levels.append(x)
        nulls.append(N)
        A_aug = torch.cat([A_aug, Qk @ Su], dim=-2)
    costs = torch.stack([_quad(x - mu, Q) for Q, mu in zip(Qs, mus)], dim=-1)
    return NullspaceLQTResult(u=u, x=x, u_levels=u_levels, x_levels=x_levels, nullspaces=nulls, state_costs=costs)


# ----------------------------------------------------------------------------------------------
# nullspace SLS (5.14–5.17)
# ----------------------------------------------------------------------------------------------


@dataclass
class NullspaceSLSResult:
    """Result of :func:`nullspace_sls` (stacked SLS quantities, Section 4.3.1).

    Attributes:
        Phi_x: ``(*B, N, N)``; Phi_u: ``(*B, M, N)`` closed-loop maps of the hierarchical controller.
        d_x: ``(*B, N)``; d_u: ``(*B, M)`` feedforward plans.
        K: ``(*B, M, N)`` lower block-triangular feedback ``Φu Φx^-1``; k: ``(*B, M)`` with
            ``k = (I - K Su) d_u``; the controller is ``u = K x + k = K (x - d_x) + d_u``.
        Phi_x1, Phi_u1, d_x1, d_u1: the primary (eSLS) solution.
        primary_cost, primary_cost_1: ``(*B,)`` expected primary state cost
            ``‖Φx Σ_w^{1/2}‖²_{Q⁽¹⁾} + ‖d_x - μ⁽¹⁾‖²_{Q⁽¹⁾}`` with and without the secondary task.
        secondary_cost, secondary_cost_1: the same for task 2 (state and control parts).
        F_1: ``(*B, M, N)``, F_2: ``(*B, M, N)``, F_u2: ``(*B, M, M)`` adaptation maps (with
            ``adaptation=True``, else ``None``): ``k = F_1 μ⁽¹⁾ + F_2 μ⁽²⁾ + F_u2 μ_u⁽²⁾``, see :meth:`adapt`.
    """

    Phi_x: torch.Tensor
    Phi_u: torch.Tensor
    d_x: torch.Tensor
    d_u: torch.Tensor
    K: torch.Tensor
    k: torch.Tensor
    Phi_x1: torch.Tensor
    Phi_u1: torch.Tensor
    d_x1: torch.Tensor
    d_u1: torch.Tensor
    primary_cost: torch.Tensor
    primary_cost_1: torch.Tensor
    secondary_cost: torch.Tensor
    secondary_cost_1: torch.Tensor
    F_1: torch.Tensor | None = None
    F_2: torch.Tensor | None = None
    F_u2: torch.Tensor | None = None

    def adapt(self, mu1: torch.Tensor, mu2: torch.Tensor, mu_u2: torch.Tensor | None = None) -> torch.Tensor:
        """Feedforward ``k (*B, M)`` for new references by matrix–vector products (Section 5.4).

        The references enter ``δd_u*`` (5.16) and ``d_u⁽¹⁾`` (A.26) linearly while ``K`` does not
        depend on them, so ``k = (I - K Su) d_u`` is a fixed linear map of ``(μ⁽¹⁾, μ⁽²⁾, μ_u⁽²⁾)``
        (the same observation as Section 4.3.2's adaptation of eSLS).

        Args:
            mu1, mu2: ``(*B, N)`` new stacked references; mu_u2: optional ``(*B, M)``.
        """
        if self.F_1 is None:
            raise ValueError("adapt needs the maps: call nullspace_sls(..., adaptation=True)")
        mu1 = _check_tensor(mu1, "mu1", 1)
        mu2 = _check_tensor(mu2, "mu2", 1)
        if mu1.shape[-1] != self.F_1.shape[-1] or mu2.shape[-1] != self.F_2.shape[-1]:
            raise ValueError(f"mu1 and mu2 must have last dimension {self.F_1.shape[-1]}")
        k = (self.F_1 @ mu1.unsqueeze(-1) + self.F_2 @ mu2.unsqueeze(-1)).squeeze(-1)
        if mu_u2 is not None:
            mu_u2 = _check_tensor(mu_u2, "mu_u2", 1)
            if mu_u2.shape[-1] != self.F_u2.shape[-1]:
                raise ValueError(f"mu_u2 must have last dimension {self.F_u2.shape[-1]}")
            k = k + (self.F_u2 @ mu_u2.unsqueeze(-1)).squeeze(-1)
        return k


def nullspace_sls(
    Sx: torch.Tensor,
    Su: torch.Tensor,
    Q1: torch.Tensor,
    mu1: torch.Tensor,
    Q2: torch.Tensor,
    mu2: torch.Tensor,
    R: torch.Tensor,
    state_dim: int,
    mu_u2: torch.Tensor | None = None,
    sigma_w: torch.Tensor | None = None,
    damping: float = 0.0,
    rtol: float | None = None,
    adaptation: bool = False,
) -> NullspaceSLSResult:
    """Nullspace feedback controller in system level synthesis (Section 5.4).

    Primary: eSLS (Algorithm 4) with ``Q⁽¹⁾, μ⁽¹⁾, R`` (no control reference). Secondary, in the
    nullspace of the primary (Definition 1, here in expectation over ``w``):

    - feedforward, Eq. (5.16): ``δd_u = (N (Suᵀ Q⁽²⁾ Su + R) N)^† (Suᵀ Q⁽²⁾ (μ⁽²⁾ - d_x⁽¹⁾) +
      R (μ_u⁽²⁾ - d_u⁽¹⁾))`` with ``N = N_{Q⁽¹⁾ Su}``. The thesis's (5.16) omits ``R`` inside the
      pseudoinverse although ``J_2(y)`` contains ``‖d_u - μ_u⁽²⁾‖²_R``; we use the minimiser of
      ``J_2(y)`` (with ``R``), which is also what (5.13) gives in the LQT case.
    - feedback, Eq. (5.17), block column ``i``: ``δΦu^i = -(N^i (S_u^{i:ᵀ} Q⁽²ⁱ⁾ S_u^{i:} + R^{i:}) N^i)^†
      (S_u^{i:ᵀ} Q⁽²ⁱ⁾ Φx⁽¹ⁱ⁾ + R^{i:} Φu⁽¹ⁱ⁾)`` with ``N^i = N_{Q⁽¹ⁱ⁾ S_u^{i:}}``; ``Q⁽ʲⁱ⁾`` and ``R^{i:}``
      are the blocks from time ``i`` on (rows and columns), ``S_u^{i:}`` the rows and columns of
      ``Su`` from time ``i`` on. The noise scale ``σ_w^i`` multiplies column ``i`` from the right and
      does not change the minimiser.

    Stacking (Section 4.2, the convention of :mod:`anticipatory.control.sls`): ``x = [x_0 .. x_{T-1}]``,
    ``u = [u_0 .. u_{T-1}]`` (the last control acts on nothing), ``w = [x_0, w_0, ..., w_{T-2}]``,
    ``Φx = Sx + Su Φu``, ``d_x = Su d_u``; ``Sx, Su`` from :func:`anticipatory.control.sls.stacked_transfer_matrices`.
    The primary feedback is :func:`anticipatory.control.sls.sls_feedback` and ``K`` comes from
    :func:`anticipatory.control.sls.feedback_from_responses`.

    Args:
        Sx: ``(*B, N, N)`` with ``N = T·state_dim``, ``Sx = (I - Z A_d)^-1`` (4.4).
        Su: ``(*B, N, M)`` with ``M = T·nu``, ``Su = Sx Z B_d``.
        Q1, Q2: ``(*B, N, N)`` PSD precisions of the primary/secondary task.
        mu1, mu2: ``(*B, N)`` stacked references.
        R: ``(*B, M, M)`` positive definite, block diagonal in time.
        state_dim: ``nx``.
        mu_u2: optional ``(*B, M)`` control reference of the secondary task (default 0).
        sigma_w: optional ``(*B, N)`` noise standard deviations for the reported expected costs
            (default 1).
        damping, rtol: nullspace/pseudoinverse options.
        adaptation: also return the maps ``F_1, F_2, F_u2`` of :meth:`NullspaceSLSResult.adapt`.

    Returns:
        :class:`NullspaceSLSResult`. Differentiable w.r.t. the references and precision values.
    """
    Sx = _check_tensor(Sx, "Sx", 2)
    Su = _check_tensor(Su, "Su", 2)
    N_, M_ = Su.shape[-2], Su.shape[-1]
    if Sx.shape[-2:] != (N_, N_):
        raise ValueError(f"Sx must be square (*B, {N_}, {N_}) for SLS, got {tuple(Sx.shape)}")
    if not isinstance(state_dim, int) or state_dim < 1 or N_ % state_dim != 0:
        raise ValueError(f"state_dim must be a positive int dividing {N_}, got {state_dim!r}")
    T = N_ // state_dim
    if M_ % T != 0:
        raise ValueError(f"Su must have T·nu columns with T={T}, got {M_}")
    nx, nu = state_dim, M_ // T
    _, _, _, Qs, mus, R = _check_lqt_inputs(
        Sx, Su, Sx.new_zeros(N_), [Q1, Q2], [mu1, mu2], R, ["Q1", "Q2"], ["mu1", "mu2"]
    )
    Q1, Q2 = Qs
    mu1, mu2 = mus
    damping = _check_nonneg(damping, "damping")
    if mu_u2 is None:
        mu_u2 = Su.new_zeros(M_)
    mu_u2 = _check_tensor(mu_u2, "mu_u2", 1)
    if mu_u2.shape[-1] != M_:
        raise ValueError(f"mu_u2 must have last dimension {M_}, got {tuple(mu_u2.shape)}")
    if sigma_w is None:
        sigma_w = Su.new_ones(N_)
    sigma_w = _check_tensor(sigma_w, "sigma_w", 1)
    if sigma_w.shape[-1] != N_:
        raise ValueError(f"sigma_w must have last dimension {N_}, got {tuple(sigma_w.shape)}")
    batch = torch.broadcast_shapes(
        Sx.shape[:-2],
        Su.shape[:-2],
        Q1.shape[:-2],
        Q2.shape[:-2],
        R.shape[:-2],
        mu1.shape[:-1],
        mu2.shape[:-1],
    )
    Sx = Sx.expand(*batch, N_, N_)
    Su = Su.expand(*batch, N_, M_)
    Q1 = Q1.expand(*batch, N_, N_)
    Q2 = Q2.expand(*batch, N_, N_)
    R = R.expand(*batch, M_, M_)
    mv = lambda A, v: (A @ v.unsqueeze(-1)).squeeze(-1)  # noqa: E731

    # --- primary eSLS, Algorithm 4: feedback by the column-wise SLS solve (A.22)-(A.23) of
    # anticipatory.control.sls, feedforward (A.26)-(A.27) from the same trailing Cholesky factor of Suᵀ Q⁽¹⁾ Su + R.
    fb = sls_feedback(Sx, Su, Q1, R, nx, nu, validate=False)
    Phi_u1, Phi_x1 = fb.Phi_u, fb.Phi_x
    d_u1 = trailing_solve(fb.U.expand(*batch, M_, M_), mv(Su.mT @ Q1, mu1).unsqueeze(-1)).squeeze(-1)
    d_x1 = mv(Su, d_u1)
    Phi_u = Phi_u1
    for i in range(T):
        r0, c0 = i * nx, i * nu
        Sui = Su[..., r0:, c0:]  # (*B, N-r0, M-c0)  S_u^{i:}
        Q1i, Q2i = Q1[..., r0:, r0:], Q2[..., r0:, r0:]
        Ri = R[..., c0:, c0:]
        P1 = Phi_u1[..., c0:, r0 : r0 + nx]  # (*B, M-c0, nx)  Φu⁽¹ⁱ⁾, Eq. (A.22)
        Px1 = Phi_x1[..., r0:, r0 : r0 + nx]  # (*B, N-r0, nx)  Φx⁽¹ⁱ⁾, Eq. (A.23)
        # Eq. (5.17): feedback in the nullspace of Q⁽¹ⁱ⁾ S_u^{i:}
        Ni = nullspace(Q1i @ Sui, damping=damping, rtol=rtol)
        Hi = Ni @ (Sui.mT @ Q2i @ Sui + Ri) @ Ni
        dP = -pinv(Hi, rtol=rtol) @ (Sui.mT @ Q2i @ Px1 + Ri @ P1)
        Phi_u = _set_block(Phi_u, c0, r0, nx, P1 + dP)
    Phi_x = Sx + Su @ Phi_u  # Eq. (4.4)
    # Eq. (5.16): feedforward in N = N_{Q⁽¹⁾ Su}
    N = nullspace(Q1 @ Su, damping=damping, rtol=rtol)
    H2 = N @ (Su.mT @ Q2 @ Su + R) @ N
    g2 = mv(Su.mT @ Q2, mu2 - d_x1) + mv(R, mu_u2 - d_u1)
    H2p = pinv(H2, rtol=rtol)
    d_u = d_u1 + mv(H2p, g2)
    d_x = mv(Su, d_u)
    # K = Φu Φx^-1 (Φx is lower block triangular with identity diagonal blocks): solve, not invert
    K = feedback_from_responses(Phi_x, Phi_u)
    k = d_u - mv(K @ Su, d_u)  # k = (I - K Su) d_u
    F_1 = F_2 = F_u2 = None
    if adaptation:
        # d_u⁽¹⁾ = G_1 μ⁽¹⁾ with G_1 = H_1^-1 Suᵀ Q⁽¹⁾; d_u = [G_1 - P (Suᵀ Q⁽²⁾ Su + R) G_1] μ⁽¹⁾
        # + P Suᵀ Q⁽²⁾ μ⁽²⁾ + P R μ_u⁽²⁾ with P = (N (Suᵀ Q⁽²⁾ Su + R) N)^†, and k = (I - K Su) d_u.
        G1 = trailing_solve(fb.U.expand(*batch, M_, M_), Su.mT @ Q1)  # (*B, M, N)
        IKS = torch.eye(M_, dtype=Su.dtype, device=Su.device) - K @ Su  # (*B, M, M)
        F_1 = IKS @ (G1 - H2p @ ((Su.mT @ Q2 @ Su + R) @ G1))
        F_2 = IKS @ (H2p @ (Su.mT @ Q2))
        F_u2 = IKS @ (H2p @ R)

    def exp_cost(Px, dx, Q, mu):
        Pw = Px * sigma_w.unsqueeze(-2)  # (*B, N, N) Φx Σ_w^{1/2}
        return (Pw * (Q @ Pw)).sum((-2, -1)) + _quad(dx - mu, Q)

    def exp_ucost(Pu, du):
        Pw = Pu * sigma_w.unsqueeze(-2)
        return (Pw * (R @ Pw)).sum((-2, -1)) + _quad(du - mu_u2, R)

    return NullspaceSLSResult(
        Phi_x=Phi_x,
        Phi_u=Phi_u,
        d_x=d_x,
        d_u=d_u,
        K=K,
        k=k,
        Phi_x1=Phi_x1,
        Phi_u1=Phi_u1,
        d_x1=d_x1,
        d_u1=d_u1,
        primary_cost=exp_cost(Phi_x, d_x, Q1, mu1),
        primary_cost_1=exp_cost(Phi_x1, d_x1, Q1, mu1),
        secondary_cost=exp_cost(Phi_x, d_x, Q2, mu2) + exp_ucost(Phi_u, d_u),
        secondary_cost_1=exp_cost(Phi_x1, d_x1, Q2, mu2) + exp_ucost(Phi_u1, d_u1),
        F_1=F_1,
        F_2=F_2,
        F_u2=F_u2,
    )


def _set_block(P: torch.Tensor, r0: int, c0: int, width: int, block: torch.Tensor) -> torch.Tensor:
    """Out-of-place ``P[..., r0:, c0:c0+width] = block`` (keeps autograd simple)."""
    pad_top = P.new_zeros(*P.shape[:-2], r0, width)
    col = torch.cat([pad_top, block], dim=-2)  # (*B, rows, width)
    left = P[..., :, :c0]
    right = P[..., :, c0 + width :]
    return torch.cat([left, col, right], dim=-1)


# The bilevel hierarchical iLQR (Section 5.5) lives in its own module (this one was past 1000 lines).
from anticipatory.control.nullspace.bilevel import BilevelILQRResult, Merit, bilevel_hierarchical_ilqr  # noqa: E402
