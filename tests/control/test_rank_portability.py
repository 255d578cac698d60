"""Rank decisions that hold on any BLAS (issue 24): the rank-sensitive solvers give the same result
when their inputs are perturbed by ~1e-15 relative and when torch runs on 1 or 2 threads.

A perturbation of 1e-15 stands in for another BLAS build (other blocking, FMA, thread split):
it moves the round-off singular values of rank-deficient products in the same way. A rank
threshold below that round-off inverts it, and the result then jumps by up to 1e15 (the AMD
EPYC/MKL failure of ``hierarchical_ik``: task errors of 1e12); a threshold at the round-off of
the decomposed product keeps the result continuous, i.e. equal to ~1e-9 here.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest
import torch

from anticipatory.control.dynamics import double_integrator
from anticipatory.control.lqt import transfer_matrices
from anticipatory.control.nullspace import (
    hierarchical_ik,
    nullspace,
    nullspace_lqt,
    nullspace_sls,
    pinv,
    task_priority_step,
)
from anticipatory.control.sls import stacked_transfer_matrices

DT = torch.float64
SEEDS = (1, 2, 3)
THREADS = (1, 2)


@contextlib.contextmanager
def _threads(n: int):
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _perturb(x: torch.Tensor, seed: int, rel: float = 1e-15) -> torch.Tensor:
    """``x (1 + rel ξ)`` elementwise, ``ξ ~ N(0, 1)`` (zeros stay zero: the sparsity pattern is kept)."""
    g = torch.Generator().manual_seed(seed)
    return x * (1.0 + rel * torch.randn(x.shape, dtype=x.dtype, generator=g))


def _variants(inputs: dict[str, torch.Tensor]):
    """(threads, inputs) for the unperturbed inputs and each perturbation seed, on 1 and 2 threads."""
    for n in THREADS:
        yield n, inputs
        for s in SEEDS:
            yield n, {k: _perturb(v, 1000 * s + i) for i, (k, v) in enumerate(inputs.items())}


def _assert_stable(solve, inputs: dict[str, torch.Tensor], rtol: float = 1e-7):
    """``solve(**inputs)`` (a tensor or a list of tensors) equals its unperturbed 1-thread value."""
    with _threads(1):
        ref = solve(**inputs)
    refs = ref if isinstance(ref, (list, tuple)) else [ref]
    for n, inp in _variants(inputs):
        with _threads(n):
            out = solve(**inp)
        outs = out if isinstance(out, (list, tuple)) else [out]
        for r, o in zip(refs, outs):
            scale = max(float(r.abs().max()), 1.0)  # the outputs here are O(1) or larger
            err = float((o - r).abs().max())
            assert err <= rtol * scale, f"{n} thread(s): max deviation {err:.3e} (scale {scale:.3e})"


def _rng(seed):
    return np.random.default_rng(seed)


def _t(a):
    return torch.as_tensor(np.asarray(a), dtype=DT)


# ---------------------------------------------------------------------------------------------
# pinv / nullspace of rank-deficient products
# ---------------------------------------------------------------------------------------------


def test_pinv_and_nullspace_of_low_rank_products_are_stable():
    rng = _rng(0)
    # rank-deficient by construction (products), batched, tall and wide
    J = _t(np.stack([rng.standard_normal((6, r)) @ rng.standard_normal((r, 9)) for r in (1, 3, 5)]))
    _assert_stable(lambda J: [pinv(J), nullspace(J)], {"J": J})
    _assert_stable(lambda J: [pinv(J.mT), nullspace(J.mT)], {"J": J})


def test_pinv_of_a_projected_matrix_is_stable():
    """``B N`` with ``N`` the nullspace of ``J`` and ``B`` partly in the row space of ``J``: its
    round-off singular values are relative to ``‖B‖`` (not to ``σ_max(B N)``)."""
    rng = _rng(1)
    Jr = rng.standard_normal((3, 8))
    Bm = np.vstack([rng.standard_normal((2, 3)) @ Jr, rng.standard_normal((2, 8))])  # 2 rows in conflict

    def solve(J, B):
        N = nullspace(J)
        return [N, task_priority_step([J, B], [J.new_ones(3), B.new_ones(4)]).dq]

    _assert_stable(solve, {"J": _t(Jr), "B": _t(Bm)})


# ---------------------------------------------------------------------------------------------
# task-priority IK
# ---------------------------------------------------------------------------------------------


def test_task_priority_step_with_conflicting_tasks_is_stable():
    rng = _rng(2)
    n = 7
    J1 = rng.standard_normal((3, n))
    J2 = np.eye(n)  # posture: in conflict with J1 in 3 directions
    J3 = rng.standard_normal((2, 3)) @ J1  # fully inside the primary's row space: J3 N2 is round-off
    J4 = rng.standard_normal((2, n))
    inputs = {f"J{i}": _t(J) for i, J in enumerate((J1, J2, J3, J4), start=1)}
    inputs.update({f"e{i}": _t(rng.standard_normal(J.shape[0])) for i, J in enumerate((J1, J2, J3, J4), start=1)})

    def solve(J1, J2, J3, J4, e1, e2, e3, e4):
        step = task_priority_step([J1, J2, J3, J4], [e1, e2, e3, e4])
        return [step.dq, step.N]

    _assert_stable(solve, inputs)
    with _threads(1):
        dq = solve(**inputs)[0]
    assert float(dq.abs().max()) < 1e3  # a round-off singular value inverted would give ~1e15


def _planar_fk(q, lengths):
    c = torch.cumsum(q, -1)
    return torch.stack([(lengths * torch.cos(c)).sum(-1), (lengths * torch.sin(c)).sum(-1)], -1)


def test_hierarchical_ik_planar_arm_is_stable():
    """The issue's case: end-effector position, then a joint posture that conflicts with it, plus
    a third task repeating the primary (exactly dependent): q must move and errors stay small."""
    lengths = _t([1.0, 0.8, 0.6, 0.4])

    def solve(x1, q_ref, q0):
        res = hierarchical_ik(
            [lambda q: _planar_fk(q, lengths), lambda q: q, lambda q: _planar_fk(q, lengths)],
            [x1, q_ref, x1],
            q0,
            max_iter=200,
        )
        assert float(res.errors[0].max()) < 1e-9, res.errors[0]
        return res.q

    inputs = {"x1": _t([1.2, 1.1]), "q_ref": _t([0.3, 0.3, 1.2, -0.5]), "q0": _t([[0.1, 0.4, 0.3, 0.2],
                                                                                    [0.3, 0.2, 0.5, 0.1]])}
    _assert_stable(solve, inputs, rtol=1e-6)
    with _threads(1):
        q = solve(**inputs)
    assert float((q - inputs["q0"]).abs().max()) > 0.1  # q left q0 (issue 24: it stayed at q0)


# ---------------------------------------------------------------------------------------------
# nullspace LQT and SLS
# ---------------------------------------------------------------------------------------------


def _sparse_Q(N: int, nx: int, blocks: dict[int, np.ndarray]) -> np.ndarray:
    Q = np.zeros((N, N))
    for t, W in blocks.items():
        Q[t * nx : (t + 1) * nx, t * nx : (t + 1) * nx] = W
    return Q


def test_nullspace_lqt_with_dependent_levels_is_stable():
    T, nx = 20, 4
    A, B = double_integrator(2, 0.1, dtype=DT)
    Sx, Su = transfer_matrices(A.expand(T, 4, 4), B.expand(T, 4, 2))
    N = T * nx
    rng = _rng(3)
    Wp = np.zeros((4, 4))
    Wp[:2, :2] = 1e2 * np.eye(2)
    Q1 = _sparse_Q(N, nx, {T // 2: Wp, T - 1: 1e2 * np.eye(4)})
    Q2 = _sparse_Q(N, nx, {T // 2: Wp, 5: Wp})  # half of it repeats the primary's via-point
    Q3 = _sparse_Q(N, nx, {5: Wp})  # entirely inside level 2: nothing is left to optimise
    Q4 = _sparse_Q(N, nx, {8: 1e-2 * Wp, 12: 1e3 * Wp})  # scales 1e-2..1e3
    inputs = {"x0": _t(rng.standard_normal(nx)), "Sx": Sx, "Su": Su, "R": 1e-2 * torch.eye(T * 2, dtype=DT)}
    for k, Q in enumerate((Q1, Q2, Q3, Q4)):
        inputs[f"Q{k}"] = _t(Q)
        inputs[f"mu{k}"] = _t(rng.standard_normal(N))

    def solve(x0, Sx, Su, R, Q0, Q1, Q2, Q3, mu0, mu1, mu2, mu3):
        res = nullspace_lqt(Sx, Su, x0, [Q0, Q1, Q2, Q3], [mu0, mu1, mu2, mu3], R)
        return res.u_levels

    _assert_stable(solve, inputs)


def test_nullspace_sls_is_stable():
    T, nx, nu = 10, 4, 2
    A, B = double_integrator(2, 0.1, dtype=DT)
    Sx, Su = stacked_transfer_matrices(A, B, horizon=T)
    N = T * nx
    rng = _rng(4)
    Wp = np.zeros((4, 4))
    Wp[:2, :2] = 1e2 * np.eye(2)
    Q1 = _sparse_Q(N, nx, {T - 1: 1e2 * np.eye(4), 4: Wp})
    Q2 = _sparse_Q(N, nx, {4: Wp, 6: Wp})  # half of it repeats the primary's via-point
    inputs = {"Sx": Sx, "Su": Su, "Q1": _t(Q1), "mu1": _t(rng.standard_normal(N)), "Q2": _t(Q2),
              "mu2": _t(rng.standard_normal(N)), "R": 1e-2 * torch.eye(T * nu, dtype=DT)}  # fmt: skip

    def solve(Sx, Su, Q1, mu1, Q2, mu2, R):
        res = nullspace_sls(Sx, Su, Q1, mu1, Q2, mu2, R, state_dim=nx)
        return [res.d_u, res.K, res.Phi_u]

    _assert_stable(solve, inputs)


@pytest.mark.parametrize("n", THREADS)
def test_thread_count_is_restored(n):
    before = torch.get_num_threads()
    with _threads(n):
        assert torch.get_num_threads() == n
    assert torch.get_num_threads() == before
    assert math.isfinite(before)
