"""Task-priority inverse kinematics (thesis Section 5.1, Eqs. 5.3–5.7).

- :func:`task_priority_step`: the task-priority step (5.5) and its recursive K-task form (5.6)
  with the augmented nullspace recursion, every projected Jacobian ``J_i N_{i-1}`` pseudoinverted
  with a rank threshold at the round-off of that product (see :mod:`anticipatory.control.nullspace.linalg`);
- :func:`hierarchical_ik`: constrained Gauss–Newton with the quadratic-penalty merit function and
  the line search (5.7).

Sign convention: the thesis writes ``δx_i = f_i(q_k) - x_i`` in (5.4) but then uses ``δq = J^† δx``
(5.5), which steps *away* from the target. We use the consistent reading ``δx_i = x_i - f_i(q_k)``
(the linearised constraint ``f_i(q_k) + J_i δq = x_i``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from anticipatory.control.nullspace.linalg import matrix_scale, pinv_and_condition, roundoff_atol
from anticipatory.control.validation import check_nonneg, check_tensor

__all__ = [
    "MAX_PENALTY",
    "TaskPriorityStep",
    "task_priority_step",
    "HierarchicalIKResult",
    "hierarchical_ik",
    "value_and_jacobian",
]

MAX_PENALTY = 1e12
"""Upper bound of the merit functions' penalty weights (ρ of :func:`hierarchical_ik`, μ of the bilevel iLQR)."""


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
        rtol: relative rank tolerance of :func:`~anticipatory.control.nullspace.linalg.pinv`; in addition,
            singular values of ``J_i N_{i-1}^A`` below the round-off bound of that product
            (``10 max(m_i, n) ε ‖J_i‖_F (1 + Σ_{j<i} κ_j)``, ``κ_j`` the condition numbers of the
            higher levels' inverted parts) count as zero.

    Returns:
        :class:`TaskPriorityStep`. Differentiable w.r.t. the Jacobians and errors.
    """
    if len(jacobians) == 0 or len(jacobians) != len(errors):
        raise ValueError(
            f"jacobians and errors must be non-empty sequences of equal length, got {len(jacobians)} and {len(errors)}"
        )
    Js = [check_tensor(f"jacobians[{i}]", J, 2) for i, J in enumerate(jacobians)]
    es = [check_tensor(f"errors[{i}]", e, 1) for i, e in enumerate(errors)]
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
    cond_sum = Js[0].new_zeros(batch)  # Σ_j κ(J_j N_{j-1}): the round-off of N_{i-1} is ≲ n ε Σ_j κ_j
    for J, e in zip(Js, es):
        JN = J @ N  # (*B, m_i, n)
        # rank threshold at the round-off of the product J_i N_{i-1} (‖N‖_2 ≤ 1), not of its own σ_max:
        # a task in conflict with the higher ones has J_i N ≈ round-off, which must not be inverted
        atol = roundoff_atol(matrix_scale(J), max(J.shape[-2], n), J.dtype, cond=cond_sum)
        JNp, cond = pinv_and_condition(JN, damping=damping, rtol=rtol, atol=atol)  # (*B, n, m_i), (*B,)
        cond_sum = cond_sum + cond
        dq = dq + (JNp @ (e - (J @ dq.unsqueeze(-1)).squeeze(-1)).unsqueeze(-1)).squeeze(-1)  # (5.6)
        N = N - JNp @ JN  # augmented nullspace recursion
        levels.append(dq)
    return TaskPriorityStep(dq=dq, dq_levels=levels, N=N)


def value_and_jacobian(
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
    q0 = check_tensor("q0", q0, 1)
    damping = check_nonneg("damping", damping)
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
        check_tensor(f"targets[{i}]", torch.as_tensor(x, dtype=q0.dtype, device=q0.device))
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
            val, J = value_and_jacobian(f, q, f"tasks[{i}]")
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
        rho = torch.where((failed | worse) & ~converged, (10.0 * rho).clamp(max=MAX_PENALTY), rho)
        converged = converged | (accepted & (step < tol))
        history.append(merit(res, rho).detach())
        if bool(converged.all()):
            break
    errors = [r.norm(dim=-1) for r in res]
    return HierarchicalIKResult(
        q=q, errors=errors, converged=converged, iterations=it, n_f=n_f, n_j=n_j, rho=rho, history=history
    )
