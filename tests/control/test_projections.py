"""Projections of anticipatory.control.projections against cvxpy (convex sets) and dense brute force (nonconvex)."""

import math

import cvxpy as cp
import numpy as np
import pytest
import torch

from anticipatory.control.projections import (
    AffineSlab,
    Bounds,
    BoxInside,
    BoxOutside,
    LinearTransform,
    PolytopeInside,
    PolytopeOutside,
    Projection,
    QuadricShell,
    SecondOrderCone,
    ZeroSet,
    rectangle,
    rotation_2d,
)

DT = torch.float64


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _cvx_project(z: np.ndarray, constraints) -> np.ndarray:
    x = cp.Variable(z.shape[0])
    prob = cp.Problem(cp.Minimize(cp.sum_squares(x - z)), constraints(x))
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    return x.value


def _check_convex(proj: Projection, zs: torch.Tensor, constraints, atol=1e-6):
    p = proj.project(zs)
    assert p.shape == zs.shape and p.dtype == zs.dtype
    assert proj.contains(p, atol=1e-8).all()
    for z, pz in zip(zs, p):
        ref = _cvx_project(z.numpy(), constraints)
        np.testing.assert_allclose(pz.numpy(), ref, atol=atol)


def test_bounds_vs_cvxpy():
    g = _gen(1)
    lo = -torch.rand(4, generator=g, dtype=DT)
    up = torch.rand(4, generator=g, dtype=DT)
    zs = 2 * torch.randn(20, 4, generator=g, dtype=DT)
    _check_convex(Bounds(lo, up), zs, lambda x: [x >= lo.numpy(), x <= up.numpy()])


def test_bounds_one_sided_and_infinite():
    zs = torch.tensor([[-2.0, 3.0], [0.5, -1.0]], dtype=DT)
    p = Bounds(upper=torch.tensor([1.0, math.inf])).project(zs)
    np.testing.assert_allclose(p.numpy(), np.minimum(zs.numpy(), [1.0, np.inf]))


@pytest.mark.parametrize("lo,up", [(-0.5, 0.7), (0.3, 0.3), (-math.inf, 0.2)])
def test_affine_slab_vs_cvxpy(lo, up):
    g = _gen(2)
    a = torch.randn(5, generator=g, dtype=DT)
    zs = torch.randn(15, 5, generator=g, dtype=DT)

    def cons(x):
        out = [a.numpy() @ x <= up]
        if np.isfinite(lo):
            out.append(a.numpy() @ x >= lo)
        return out

    _check_convex(AffineSlab(a, lo, up), zs, cons)


def test_ball_vs_cvxpy():
    g = _gen(3)
    c = torch.randn(3, generator=g, dtype=DT)
    zs = c + 2 * torch.randn(20, 3, generator=g, dtype=DT)
    _check_convex(QuadricShell.ball(1.3, c), zs, lambda x: [cp.norm(x - c.numpy()) <= 1.3])


def test_soc_vs_cvxpy():
    g = _gen(4)
    zs = torch.randn(30, 4, generator=g, dtype=DT)
    zs[:5, -1] = -5.0  # polar cone case
    zs[5:10, -1] = 5.0  # inside case
    _check_convex(SecondOrderCone(), zs, lambda x: [cp.norm(x[:-1]) <= x[-1]])


def test_box_inside_vs_cvxpy():
    g = _gen(5)
    w = 0.2 + torch.rand(3, generator=g, dtype=DT)
    c = torch.randn(3, generator=g, dtype=DT)
    zs = c + 2 * torch.randn(20, 3, generator=g, dtype=DT)
    _check_convex(BoxInside(w, c), zs, lambda x: [cp.abs(x - c.numpy()) <= w.numpy()])


def test_polytope_inside_vs_cvxpy():
    g = _gen(6)
    A = torch.randn(6, 3, generator=g, dtype=DT)
    b = torch.rand(6, generator=g, dtype=DT) + 0.1  # contains the origin
    zs = 3 * torch.randn(12, 3, generator=g, dtype=DT)
    _check_convex(PolytopeInside(A, b), zs, lambda x: [A.numpy() @ x <= b.numpy()], atol=1e-5)


def test_linear_transform_scaled_rotated_box_vs_cvxpy():
    g = _gen(7)
    theta = 0.7
    Q = rotation_2d(theta)
    s = torch.tensor([1.0, 3.0], dtype=DT)
    c = torch.tensor([0.5, -0.2], dtype=DT)
    A = torch.diag(s) @ Q.T
    zs = c + 2 * torch.randn(20, 2, generator=g, dtype=DT)
    proj = LinearTransform(BoxInside(1.0), rotation=Q, scale=s, center=c)
    _check_convex(proj, zs, lambda x: [cp.norm(A.numpy() @ (x - c.numpy()), "inf") <= 1.0])


def test_zero_set():
    z = torch.randn(3, 4, dtype=DT)
    assert torch.equal(ZeroSet().project(z), torch.zeros_like(z))
    assert not ZeroSet().contains(z).any()
    assert ZeroSet().contains(torch.zeros(2, 3, dtype=DT)).all()


# ----------------------------------------------------------------------------- nonconvex: brute force

_H = 4e-3
_AX = np.arange(-2.2, 2.2, _H)
_GRID = np.stack(np.meshgrid(_AX, _AX, indexing="ij"), -1).reshape(-1, 2)


def _brute(zs: torch.Tensor, feasible: np.ndarray, proj: Projection):
    """Nearest feasible grid point distance vs the projection's distance (both in 2D)."""
    pts = _GRID[feasible]
    p = proj.project(zs)
    assert proj.contains(p, atol=1e-9).all()
    for z, pz in zip(zs.numpy(), p.numpy()):
        d_ref = np.sqrt(((pts - z) ** 2).sum(-1).min())
        d = np.linalg.norm(pz - z)
        assert abs(d - d_ref) <= 2 * _H, (z, d, d_ref)


def _pts(seed, n=15, scale=1.0):
    return scale * (2 * torch.rand(n, 2, generator=_gen(seed), dtype=DT) - 1)


def test_outside_ball_and_annulus_brute_force():
    c = np.array([0.2, -0.1])
    r = np.linalg.norm(_GRID - c, axis=-1)
    _brute(_pts(10), r >= 0.8, QuadricShell.outside_ball(0.8, torch.tensor(c)))
    _brute(_pts(11, scale=1.5), (r >= 0.5) & (r <= 1.2), QuadricShell.annulus(0.5, 1.2, torch.tensor(c)))


def test_box_outside_brute_force():
    w = np.array([0.9, 0.4])
    c = np.array([0.1, 0.2])
    feas = (np.abs(_GRID - c) >= w).any(-1)
    _brute(_pts(12), feas, BoxOutside(torch.tensor(w), torch.tensor(c)))


def test_box_outside_square_matches_eq_3_13():
    # Eq. (3.13): for a square, only the coordinate k = argmax |x_k| moves, to l·sign(x_k)
    z = torch.tensor([[0.3, -0.5], [0.1, 0.05], [2.0, 0.0]], dtype=DT)
    p = BoxOutside(1.0).project(z)
    np.testing.assert_allclose(p.numpy(), [[0.3, -1.0], [1.0, 0.05], [2.0, 0.0]])


def test_polytope_outside_brute_force():
    A = np.array([[1.0, 0.2], [-0.3, 1.0], [-1.0, -0.5], [0.4, -1.0]])
    b = np.array([0.8, 0.6, 0.7, 0.5])
    feas = (_GRID @ A.T >= b).any(-1)
    _brute(_pts(13), feas, PolytopeOutside(torch.tensor(A), torch.tensor(b)))


def test_rotated_rectangle_outside_brute_force():
    theta, c, h = 0.6, np.array([0.2, 0.1]), np.array([0.9, 0.3])
    R = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    local = (_GRID - c) @ R  # Rᵀ(x − c)
    feas = (np.abs(local) >= h).any(-1)
    _brute(_pts(14), feas, rectangle(torch.tensor(c), torch.tensor(h), theta, inside=False))


# ----------------------------------------------------------------------------- batching, gradients, errors


def test_batched_parameters_equal_loop():
    g = _gen(20)
    c = torch.randn(5, 3, generator=g, dtype=DT)
    z = torch.randn(5, 3, generator=g, dtype=DT) * 2
    for make in (lambda cc: QuadricShell.ball(0.7, cc), lambda cc: BoxOutside(0.8, cc), lambda cc: BoxInside(0.5, cc)):
        batched = make(c).project(z)
        loop = torch.stack([make(c[i]).project(z[i]) for i in range(5)])
        torch.testing.assert_close(batched, loop)


def test_projection_follows_dtype_and_leading_dims():
    z = torch.randn(2, 3, 4, 2, dtype=torch.float32)
    p = rectangle(torch.zeros(2), torch.ones(2), 0.3, inside=False).project(z)
    assert p.shape == z.shape and p.dtype == torch.float32


def test_gradcheck_away_from_kinks():
    g = _gen(30)
    z_out = 3 + torch.rand(4, 3, generator=g, dtype=DT)  # outside the unit ball / slab
    assert torch.autograd.gradcheck(QuadricShell.ball(1.0).project, (z_out.requires_grad_(),))
    a = torch.tensor([1.0, -2.0, 0.5], dtype=DT)
    assert torch.autograd.gradcheck(AffineSlab(a, -0.1, 0.1).project, (z_out.clone().requires_grad_(),))
    z_soc = torch.tensor([[1.0, 2.0, 0.3], [0.5, -1.0, -0.2]], dtype=DT, requires_grad=True)  # boundary case
    assert torch.autograd.gradcheck(SecondOrderCone().project, (z_soc,))
    z_in = torch.tensor([[0.1, 0.35], [-0.5, 0.05]], dtype=DT, requires_grad=True)  # strictly inside
    rect = rectangle(torch.zeros(2, dtype=DT), torch.tensor([1.0, 0.5], dtype=DT), 0.2, inside=False)
    assert torch.autograd.gradcheck(rect.project, (z_in,))


def test_bad_inputs():
    with pytest.raises(ValueError, match="lower must be <= upper"):
        Bounds(torch.ones(2), torch.zeros(2))
    with pytest.raises(ValueError, match="lower must be <= upper"):
        AffineSlab(torch.ones(2), 1.0, 0.0)
    with pytest.raises(ValueError, match="lower must be <= upper"):
        QuadricShell(2.0, 1.0)
    with pytest.raises(ValueError, match="NaN"):
        Bounds(torch.tensor([float("nan")]), 1.0)
    with pytest.raises(ValueError, match="last dimension 3"):
        Bounds(torch.zeros(3), torch.ones(3)).project(torch.zeros(2, 2, dtype=DT))
    with pytest.raises(ValueError, match="last dimension"):
        PolytopeOutside(torch.eye(2), torch.ones(2)).project(torch.zeros(4, dtype=DT))
    with pytest.raises(ValueError, match="b must have shape"):
        PolytopeInside(torch.eye(2), torch.ones(3))
    with pytest.raises(TypeError, match="torch.Tensor"):
        BoxInside(1.0).project([0.0, 1.0])
    with pytest.raises(ValueError, match="orthogonal"):
        LinearTransform(BoxInside(1.0), rotation=torch.tensor([[1.0, 1.0], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="separable"):
        LinearTransform(BoxOutside(1.0), scale=torch.tensor([1.0, 2.0]))
    with pytest.raises(ValueError, match="n\\+1"):
        SecondOrderCone().project(torch.zeros(3, 1, dtype=DT))
