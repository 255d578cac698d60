"""Dynamics (control/dynamics.py) against independent references: scipy's matrix exponential,
finite differences, the ellipsoidal limit surface worked out in numpy, hand-checked modes."""

import math

import numpy as np
import pytest
import scipy.linalg
import torch

from anticipatory.control.dynamics import (
    PusherSliderParams,
    PushMode,
    contact_face,
    double_integrator,
    motion_cone,
    planar_arm_fk,
    planar_arm_jacobian,
    pusher_slider_mode,
    pusher_slider_step,
    pusher_slider_xdot,
)

D = torch.float64
P = PusherSliderParams()
TOUCH = -(P.r_s + P.r_p)  # pusher centre on the left face, in the face frame


# ------------------------------------------------------------------ double integrator


@pytest.mark.parametrize("dim,order", [(1, 2), (3, 2), (2, 3), (2, 1)])
def test_double_integrator_vs_expm(dim, order):
    dt = 0.07
    n = dim * order
    Ac = np.zeros((n, n))
    Bc = np.zeros((n, dim))
    for i in range(order - 1):
        Ac[i * dim : (i + 1) * dim, (i + 1) * dim : (i + 2) * dim] = np.eye(dim)
    Bc[(order - 1) * dim :] = np.eye(dim)
    M = np.zeros((n + dim, n + dim))
    M[:n, :n], M[:n, n:] = Ac, Bc
    E = scipy.linalg.expm(M * dt)  # zero-order hold discretisation
    A, B = double_integrator(dim, dt, order)
    np.testing.assert_allclose(A.numpy(), E[:n, :n], atol=1e-14)
    np.testing.assert_allclose(B.numpy(), E[:n, n:], atol=1e-14)


# ------------------------------------------------------------------ planar arm


def test_planar_arm_fk_hand_checked():
    L = [1.0, 0.5, 0.25]
    q = torch.tensor([math.pi / 2, -math.pi / 2, math.pi / 2], dtype=D)
    # link 1 up (0,1), link 2 right (+0.5,0), link 3 up (0,0.25)
    np.testing.assert_allclose(planar_arm_fk(q, L).numpy(), [0.5, 1.25], atol=1e-15)
    np.testing.assert_allclose(planar_arm_fk(q, L, orientation=True).numpy(), [0.5, 1.25, math.pi / 2])
    pts = planar_arm_fk(q, L, all_links=True)
    np.testing.assert_allclose(pts.numpy(), [[0, 0], [0, 1], [0.5, 1], [0.5, 1.25]], atol=1e-15)


def test_planar_arm_jacobian_vs_finite_differences_and_batched():
    g = torch.Generator().manual_seed(0)
    L = torch.tensor([0.6, 0.5, 0.4, 0.3], dtype=D)
    q = torch.randn(5, 4, generator=g, dtype=D)
    J = planar_arm_jacobian(q, L, orientation=True)
    eps = 1e-6
    for b in range(5):
        fd = np.zeros((3, 4))
        for i in range(4):
            e = torch.zeros(4, dtype=D)
            e[i] = eps
            fd[:, i] = (
                (planar_arm_fk(q[b] + e, L, True) - planar_arm_fk(q[b] - e, L, True)) / (2 * eps)
            ).numpy()
        np.testing.assert_allclose(J[b].numpy(), fd, atol=1e-9)
        np.testing.assert_allclose(planar_arm_fk(q[b], L).numpy(), planar_arm_fk(q, L)[b].numpy())
    assert torch.autograd.gradcheck(lambda z: planar_arm_fk(z, L, True), (q.clone().requires_grad_(),))


def test_planar_arm_bad_input():
    with pytest.raises(ValueError, match="lengths must have shape"):
        planar_arm_fk(torch.zeros(3, dtype=D), [1.0, 1.0])
    with pytest.raises(TypeError, match="q must be a torch.Tensor"):
        planar_arm_jacobian([0.0, 0.0], [1.0, 1.0])


# ------------------------------------------------------------------ pusher-slider


def _state(p_y=0.01, v=(0.1, 0.0), p_x=TOUCH, q_s=(0.0, 0.0, 0.0)):
    return torch.tensor([*q_s, p_x, p_y, *v], dtype=D)


def _limit_surface_edge(yc, sign, mu=P.mu_p, c=P.c, xc=-P.r_s):
    """v_t/v_n of the slider's contact point for a pusher force on a friction-cone edge,
    from the ellipsoidal limit surface: twist ∝ (f_x, f_y, m / c^2), m = x_c f_y - y_c f_x."""
    fx, fy = 1.0, sign * mu
    m = xc * fy - yc * fx
    vx, vy, om = fx, fy, m / c**2
    return (vy + om * xc) / (vx - om * yc)


@pytest.mark.parametrize("yc", [-0.04, -0.01, 0.0, 0.02, 0.05])
def test_motion_cone_edges_vs_limit_surface(yc):
    g_up, g_dn = motion_cone(torch.tensor(yc, dtype=D))
    np.testing.assert_allclose(g_up.item(), _limit_surface_edge(yc, +1), rtol=1e-12)
    np.testing.assert_allclose(g_dn.item(), _limit_surface_edge(yc, -1), rtol=1e-12)
    assert g_dn < g_up


def test_modes_hand_checked():
    g_up, g_dn = (v.item() for v in motion_cone(torch.tensor(0.01, dtype=D)))
    vn = 0.1
    cases = [
        (_state(v=(vn, 0.0)), PushMode.STICKING),  # straight push, inside the cone
        (_state(v=(vn, 0.99 * g_up * vn)), PushMode.STICKING),  # just inside the upper edge
        (_state(v=(vn, 0.99 * g_dn * vn)), PushMode.STICKING),
        (_state(v=(vn, 1.01 * g_up * vn)), PushMode.SLIDING_UP),  # just outside
        (_state(v=(vn, 1.01 * g_dn * vn)), PushMode.SLIDING_DOWN),
        (_state(v=(vn, 1.0)), PushMode.SLIDING_UP),
        (_state(v=(0.0, 0.0)), PushMode.SEPARATION),  # zero normal velocity
        (_state(v=(0.0, 0.05)), PushMode.SEPARATION),
        (_state(v=(-vn, 0.0)), PushMode.SEPARATION),  # pulling away
        (_state(p_x=TOUCH - 0.01), PushMode.SEPARATION),  # not touching
        (_state(p_y=P.r_s + 0.001), PushMode.SEPARATION),  # beyond the face's end
    ]
    x = torch.stack([c[0] for c in cases])
    modes = pusher_slider_mode(x)
    assert modes.tolist() == [int(c[1]) for c in cases]
    for i, (xi, mode) in enumerate(cases):  # batched equals the per-sample loop
        assert pusher_slider_mode(xi).item() == mode
        u = torch.tensor([0.3, -0.2], dtype=D)
        np.testing.assert_allclose(pusher_slider_xdot(x, u)[i].numpy(), pusher_slider_xdot(xi, u).numpy())


def _contact_point_velocity(x, xd):
    """World velocity of the slider's material point under the contact and of the pusher."""
    th = x[2].item()
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    r_c = R @ np.array([-P.r_s, x[4].item()])  # contact point (left face) relative to the CoM
    v_body = xd[:2].numpy() + xd[2].item() * np.array([-r_c[1], r_c[0]])
    v_pusher = R @ x[5:7].numpy()  # the pusher velocity is resolved in the slider frame
    return R.T @ v_body, R.T @ v_pusher  # both in the slider frame


def test_sticking_kinematics_and_sliding_consistency():
    g_up, g_dn = (v.item() for v in motion_cone(torch.tensor(0.02, dtype=D)))
    u = torch.zeros(2, dtype=D)
    # Sticking: the slider's contact point moves with the pusher, the pusher stays put in F_s.
    x = _state(p_y=0.02, v=(0.1, 0.03), q_s=(0.3, -0.2, 0.7))
    xd = pusher_slider_xdot(x, u)
    vb, vp = _contact_point_velocity(x, xd)
    np.testing.assert_allclose(vb, vp, atol=1e-12)
    np.testing.assert_allclose(xd[3:5].numpy(), 0.0, atol=1e-15)
    # Sliding up: normal velocities agree, the slider point moves along the upper cone edge, the
    # pusher slides along the face by the tangential difference.
    x = _state(p_y=0.02, v=(0.1, 0.2), q_s=(0.3, -0.2, 0.7))
    xd = pusher_slider_xdot(x, u)
    vb, vp = _contact_point_velocity(x, xd)
    np.testing.assert_allclose(vb[0], vp[0], atol=1e-12)
    np.testing.assert_allclose(vb[1] / vb[0], g_up, rtol=1e-10)
    np.testing.assert_allclose(xd[4].item(), vp[1] - vb[1], atol=1e-12)
    # Continuity across the cone edge (sticking on one side, sliding down on the other).
    a = pusher_slider_xdot(_state(p_y=0.02, v=(0.1, g_dn * 0.1 * (1 + 1e-9))), u)
    b = pusher_slider_xdot(_state(p_y=0.02, v=(0.1, g_dn * 0.1 * (1 - 1e-9))), u)
    assert pusher_slider_mode(_state(p_y=0.02, v=(0.1, g_dn * 0.1 * (1 - 1e-9)))) == PushMode.STICKING
    np.testing.assert_allclose(a.numpy(), b.numpy(), atol=1e-9)
    # Separation: the slider is at rest and the pusher moves freely.
    x = _state(p_x=TOUCH - 0.02, v=(0.1, -0.05))
    xd = pusher_slider_xdot(x, torch.tensor([1.0, 2.0], dtype=D))
    np.testing.assert_allclose(xd.numpy(), [0, 0, 0, 0.1, -0.05, 1.0, 2.0], atol=1e-15)


def test_face_switching_is_rotation_equivariant():
    """Pushing the bottom face is pushing the left face described in a slider frame turned by -90°."""
    u = torch.tensor([0.2, 0.1], dtype=D)
    x_left = _state(p_y=0.015, v=(0.1, 0.02), q_s=(0.0, 0.0, 0.4))
    # The same physical situation with the slider frame turned by -90° (θ' = θ - 90°): the pusher
    # is now below the slider (bottom face) and slider-frame components transform with R(+90°).
    rot = np.array([[0.0, -1.0], [1.0, 0.0]])  # R(+90°)
    qf = rot @ x_left[3:5].numpy()
    v = rot @ x_left[5:7].numpy()
    uu = rot @ u.numpy()
    x_bot = torch.tensor([0.0, 0.0, 0.4 - math.pi / 2, *qf, *v], dtype=D)
    assert contact_face(x_left[3:5]).item() == 0 and contact_face(x_bot[3:5]).item() == 1
    a = pusher_slider_xdot(x_left, u)
    b = pusher_slider_xdot(x_bot, torch.tensor(uu, dtype=D))
    assert pusher_slider_mode(x_left) == pusher_slider_mode(x_bot) == PushMode.STICKING
    np.testing.assert_allclose(b[:3].numpy(), a[:3].numpy(), atol=1e-14)  # same world motion
    np.testing.assert_allclose(b[3:5].numpy(), rot @ a[3:5].numpy(), atol=1e-14)
    # faces: left, bottom, right, top
    pts = torch.tensor([[-0.06, 0.01], [0.01, -0.06], [0.06, -0.02], [0.0, 0.07]], dtype=D)
    assert contact_face(pts).tolist() == [0, 1, 2, 3]
    # right face, pushing in -x of the slider frame moves the slider to -x
    x = torch.tensor([0, 0, 0, P.r_s + P.r_p, 0.0, -0.1, 0.0], dtype=D)
    xd = pusher_slider_xdot(x, torch.zeros(2, dtype=D))
    assert pusher_slider_mode(x) == PushMode.STICKING and xd[0] < 0 and abs(xd[1]) < 1e-15


@pytest.mark.parametrize("v", [(0.1, 0.01), (0.1, 0.3), (0.1, -0.3), (-0.1, 0.02)])
def test_step_gradcheck_away_from_switches(v):
    x = _state(p_y=0.012, v=v, q_s=(0.1, 0.2, 0.3)).requires_grad_()
    u = torch.tensor([0.5, -0.4], dtype=D, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: pusher_slider_step(a, b, 0.01), (x, u))


def test_push_bad_input():
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 7\)"):
        pusher_slider_xdot(torch.zeros(6, dtype=D), torch.zeros(2, dtype=D))
    with pytest.raises(ValueError, match=r"u must have shape \(\.\.\., 2\)"):
        pusher_slider_xdot(torch.zeros(7, dtype=D), torch.zeros(3, dtype=D))
    with pytest.raises(ValueError, match="dt must be"):
        pusher_slider_step(torch.zeros(7, dtype=D), torch.zeros(2, dtype=D), dt=-1.0)
    with pytest.raises(ValueError, match="c > mu_p"):
        PusherSliderParams(c=0.001)
    with pytest.raises(ValueError, match="r_s must be"):
        PusherSliderParams(r_s=-1.0)


def test_project_contact_puts_a_penetrating_pusher_back_on_its_face():
    """An approaching pusher that would end inside the slider ends on the face instead."""
    import dataclasses

    from anticipatory.control.dynamics import PusherSliderParams, pusher_slider_step

    P = PusherSliderParams(r_s=0.06, r_p=0.005)
    Pp = dataclasses.replace(P, project_contact=True)
    reach = P.r_s + P.r_p
    # left face, 3 mm outside (separation), approaching at 0.1 m/s: a 0.05 s step ends 2 mm inside
    x = torch.tensor([0.0, 0.0, 0.0, -(reach + 3e-3), 0.01, 0.1, 0.0], dtype=torch.float64)
    u = torch.zeros(2, dtype=torch.float64)
    plain, proj = pusher_slider_step(x, u, 0.05, P), pusher_slider_step(x, u, 0.05, Pp)
    assert float(plain[3]) > -reach + 1.5e-3  # the plain Euler step penetrates
    assert float(proj[3]) == pytest.approx(-reach)
    assert float(proj[4]) == pytest.approx(float(plain[4]))
    torch.testing.assert_close(proj[[0, 1, 2, 5, 6]], plain[[0, 1, 2, 5, 6]])
    # a pusher outside stays exactly where the plain step puts it (batched)
    xs = torch.stack([x, torch.tensor([0.0, 0.0, 0.3, -0.1, 0.02, -0.05, 0.01], dtype=torch.float64)])
    out = pusher_slider_step(xs, torch.zeros(2, 2, dtype=torch.float64), 0.05, Pp)
    torch.testing.assert_close(out[1], pusher_slider_step(xs[1], u, 0.05, P))
