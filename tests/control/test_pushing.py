"""anticipatory.control.pushing: Section 6.1 (k-NN retrieval, DS/DC/WS-DDP costs, trust-region tracking) and the
hybrid pusher-slider dynamics it plans with (Appendix A.1), checked per mode and face."""

import math

import numpy as np
import pytest
import torch
from sklearn.neighbors import NearestNeighbors
from torch.func import jacrev

from anticipatory.control.dynamics import PushMode, contact_face, motion_cone, pusher_slider_mode, pusher_slider_step
from anticipatory.control.pushing import (
    PUSHING_PARAMS,
    CornerMargin,
    DemoGuidedPushing,
    PushCostConfig,
    PushDemo,
    contact_events,
    initial_state,
    knn_retrieve,
    plan_push,
    pose_errors,
    pusher_slider_jacobians,
    slider_corners,
    soft_threshold,
    switch_weights,
    terminal_weights,
    trust_region_control,
)

D = torch.float64
P = PUSHING_PARAMS
TOUCH = -(P.r_s + P.r_p)  # pusher centre on a face, face-frame x


def _rot(face):
    a = face * math.pi / 2
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def _state(face, p_y, v_f, pose=(0.01, -0.02, 0.3)):
    """State with the pusher at face-frame (TOUCH, p_y) and face-frame velocity v_f."""
    q_f = _rot(face) @ np.array([TOUCH, p_y])
    v = _rot(face) @ np.asarray(v_f, dtype=float)
    return torch.tensor([*pose, *q_f, *v], dtype=D)


def _mode_cases():
    """(face, p_y, v_f, mode) away from every mode boundary."""
    cases = []
    for face in range(4):
        p_y = 0.02
        g_up, g_dn = (float(g) for g in motion_cone(torch.tensor(p_y, dtype=D), P))
        v_n = 0.05
        cases += [
            (face, p_y, (v_n, 0.5 * (g_up + g_dn) * v_n), PushMode.STICKING),
            (face, p_y, (v_n, (g_up + 0.5) * v_n), PushMode.SLIDING_UP),
            (face, p_y, (v_n, (g_dn - 0.5) * v_n), PushMode.SLIDING_DOWN),
            (face, p_y, (-v_n, 0.01), PushMode.SEPARATION),
        ]
    return cases


@pytest.mark.parametrize("face,p_y,v_f,mode", _mode_cases())
def test_step_jacobian_vs_finite_differences_per_mode(face, p_y, v_f, mode):
    x = _state(face, p_y, v_f)
    u = torch.tensor([0.3, -0.2], dtype=D)
    assert int(pusher_slider_mode(x, P)) == int(mode)
    assert int(contact_face(x[3:5], P)) == face
    dt = 0.05
    A, B = jacrev(lambda a, b: pusher_slider_step(a, b, dt, P), argnums=(0, 1))(x, u)
    eps = 1e-7
    xn, un = x.numpy(), u.numpy()

    def f(a, b):
        return pusher_slider_step(torch.tensor(a), torch.tensor(b), dt, P).numpy()

    A_fd = np.stack([(f(xn + eps * e, un) - f(xn - eps * e, un)) / (2 * eps) for e in np.eye(7)], -1)
    B_fd = np.stack([(f(xn, un + eps * e) - f(xn, un - eps * e)) / (2 * eps) for e in np.eye(2)], -1)
    np.testing.assert_allclose(A.numpy(), A_fd, atol=1e-7, rtol=1e-6)
    np.testing.assert_allclose(B.numpy(), B_fd, atol=1e-9)
    if mode == PushMode.SEPARATION:  # the slider does not move
        assert np.abs(A.numpy()[:3, 3:]).max() == 0.0


def _boundary_cases():
    """States 1e-5 (m or relative) on either side of each mode boundary of Table A.1, per face:
    the contact distance (ψ, with the tolerance), the face's end (|p_y| = r_s), the motion-cone
    edges (sticking ↔ sliding) and the normal velocity sign (φ)."""
    d = 1e-5
    reach = P.r_s + P.r_p + P.contact_tol
    cases = []
    for face in range(4):
        p_y = 0.02
        g_up, g_dn = (float(g) for g in motion_cone(torch.tensor(p_y, dtype=D), P))
        v_n, v_mid = 0.05, 0.5 * (g_up + g_dn) * 0.05
        for s in (-1, 1):
            cases += [
                (face, (-reach + s * d, p_y), (v_n, v_mid)),  # touching / just out of reach
                (face, (TOUCH, s * (P.r_s - s * d)), (v_n, v_mid * 0.1)),  # just on / off the face's end
                (face, (TOUCH, p_y), (v_n, g_up * v_n * (1 + s * d))),  # upper cone edge
                (face, (TOUCH, p_y), (v_n, g_dn * v_n * (1 + s * d))),  # lower cone edge
                (face, (TOUCH, p_y), (s * d, 0.0)),  # pushing / receding
            ]
    return cases


@pytest.mark.parametrize("face,q,v_f", _boundary_cases())
def test_jacobians_vs_finite_differences_at_mode_boundaries(face, q, v_f):
    """pusher_slider_jacobians (the derivatives iLQR plans with) equal central differences of the
    step 1e-5 from each mode boundary, on both sides (the stencil, 1e-8, stays in the mode)."""
    q_f = _rot(face) @ np.asarray(q)
    v = _rot(face) @ np.asarray(v_f, dtype=float)
    x = torch.tensor([0.01, -0.02, 0.3, *q_f, *v], dtype=D)
    u = torch.tensor([0.3, -0.2], dtype=D)
    dt, eps = 0.05, 1e-8
    A, B = pusher_slider_jacobians(x, u, dt, P)
    w = torch.cat([x, u])
    mode = int(pusher_slider_mode(x, P))
    cols = []
    for e in torch.eye(9, dtype=D):
        xp, xm = w + eps * e, w - eps * e
        assert int(pusher_slider_mode(xp[:7], P)) == mode == int(pusher_slider_mode(xm[:7], P))
        cols.append((pusher_slider_step(xp[:7], xp[7:], dt, P) - pusher_slider_step(xm[:7], xm[7:], dt, P)) / (2 * eps))
    J = torch.stack(cols, -1).numpy()
    np.testing.assert_allclose(torch.cat([A, B], -1).numpy(), J, atol=2e-6, rtol=1e-5)


def test_jacobians_vs_finite_differences_along_the_demonstrations():
    """Along the three committed demonstrations (separation, contact onset, sticking, sliding and
    face switches: every state a DS-DDP plan starts from), the Jacobians equal central differences
    of the step wherever the stencil stays in one mode and face."""
    from anticipatory.experiments.pushing.demos import load_demos

    demos = load_demos()
    x = torch.cat([d.x[:-1] for d in demos])  # (3T, 7)
    u = torch.cat([d.u for d in demos])
    dt, eps = demos[0].dt, 1e-7
    A, B = pusher_slider_jacobians(x, u, dt, P)
    w = torch.cat([x, u], -1)
    mode, face = pusher_slider_mode(x, P), contact_face(x[:, 3:5], P)
    same = torch.ones(x.shape[0], dtype=torch.bool)
    cols = []
    for e in torch.eye(9, dtype=D):
        xp, xm = w + eps * e, w - eps * e
        for v in (xp, xm):
            same &= (pusher_slider_mode(v[:, :7], P) == mode) & (contact_face(v[:, 3:5], P) == face)
        cols.append((pusher_slider_step(xp[:, :7], xp[:, 7:], dt, P) - pusher_slider_step(xm[:, :7], xm[:, 7:], dt, P))
                    / (2 * eps))  # fmt: skip
    J = torch.stack(cols, -1)
    assert int(same.sum()) > 0.4 * x.shape[0]  # the rest of the states are at rest: v_n = 0 is the φ boundary
    assert set(mode[same].tolist()) == {0, 1, 2, 3}  # every mode is checked
    np.testing.assert_allclose(torch.cat([A, B], -1)[same].numpy(), J[same].numpy(), atol=2e-7, rtol=1e-6)


@pytest.mark.parametrize("face,p_y,v_f,mode", _mode_cases()[::3])
def test_batched_forward_jacobians_match_jacrev(face, p_y, v_f, mode):
    x = torch.stack([_state(face, p_y, v_f), _state(face, -p_y, v_f)])
    u = torch.tensor([[0.3, -0.2], [0.0, 0.1]], dtype=D)
    A, B = pusher_slider_jacobians(x, u, 0.05, P)
    for i in range(2):
        Ai, Bi = jacrev(lambda a, b: pusher_slider_step(a, b, 0.05, P), argnums=(0, 1))(x[i], u[i])
        torch.testing.assert_close(A[i], Ai, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(B[i], Bi, rtol=1e-12, atol=1e-14)


def test_cost_derivatives_match_autodiff():
    """The closed-form derivatives given to iLQR equal torch.func's on the dynamic states."""
    demos = _demos()
    prob = DemoGuidedPushing(demos)
    g = torch.Generator().manual_seed(2)
    target = torch.tensor([[0.1, 0.02, 0.2]], dtype=D)
    z0 = prob.augment(initial_state(), target, torch.tensor([1]))
    u = demos[1].u[None] + 0.4 * torch.randn(1, prob.T, 2, generator=g, dtype=D)  # some |u| > u_l
    from torch.func import hessian

    from anticipatory.control.ilqr import rollout

    z = rollout(prob.dynamics, z0, u)[0]  # (T+1, n)
    for cost in (prob.running_ds, prob.running_dc):
        for t in (0, int(prob.events[1][0][0]), 7):
            tt = torch.tensor(t)
            lx, lu, lxx, lux, luu = cost.derivatives(z[t], u[0, t], tt)
            zt, ut = z[t], u[0, t]
            gx = jacrev(lambda a, c=cost, b=ut, s=tt: c(a, b, s))(zt)
            gu = jacrev(lambda b, c=cost, a=zt, s=tt: c(a, b, s))(ut)
            H = hessian(lambda w, c=cost, s=tt: c(w[:-2], w[-2:], s))(torch.cat([zt, ut]))
            torch.testing.assert_close(lx[:7], gx[:7])
            torch.testing.assert_close(lu, gu)
            torch.testing.assert_close(lxx[:7, :7], H[:7, :7])
            torch.testing.assert_close(luu, H[-2:, -2:])
            torch.testing.assert_close(lux[:, :7], H[-2:, :7])
    vx, Vxx = prob.terminal_cost.derivatives(z[-1])
    torch.testing.assert_close(vx[:7], jacrev(prob.terminal)(z[-1])[:7])
    torch.testing.assert_close(Vxx[:7, :7], hessian(prob.terminal)(z[-1])[:7, :7])


def test_corner_margin_derivatives_match_autodiff():
    """CornerMargin: value = base + w Σ max(0, d0 − ‖q_f − c_k‖)² (numpy), gradient = autodiff of the
    value, Hessian block the PSD Gauss–Newton one; the config wires it into both running costs."""
    prob = DemoGuidedPushing(_demos(), config=PushCostConfig(corner_margin=0.02, corner_weight=1e5))
    assert isinstance(prob.running_ds, CornerMargin) and isinstance(prob.running_dc, CornerMargin)
    cost, base = prob.running_dc, prob.running_dc.base
    g = torch.Generator().manual_seed(0)
    z = prob.augment(initial_state(), torch.zeros(40, 3, dtype=D), torch.zeros(40, dtype=torch.long))
    z[:, 3:5] = 0.06 * torch.sign(torch.randn(40, 2, generator=g, dtype=D)) + 0.015 * torch.randn(
        40, 2, generator=g, dtype=D
    )  # near the corners, inside and outside the margin
    u = torch.randn(40, 2, generator=g, dtype=D)
    t = torch.full((40,), 3, dtype=torch.long)
    corners = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]]) * P.r_s
    d = np.linalg.norm(z[:, None, 3:5].numpy() - corners[None], axis=-1)
    want = base(z, u, t).numpy() + 1e5 * (np.maximum(0.0, 0.02 - d) ** 2).sum(-1)
    np.testing.assert_allclose(cost(z, u, t).numpy(), want, rtol=1e-12)
    np.testing.assert_allclose(slider_corners(P.r_s).numpy(), corners)
    lx, lu, lxx, lux, luu = cost.derivatives(z, u, t)
    gz = torch.func.vmap(torch.func.grad(lambda zz, uu, tt: cost(zz, uu, tt)))(z, u, t)
    gu = torch.func.vmap(torch.func.grad(lambda uu, zz, tt: cost(zz, uu, tt)))(u, z, t)
    torch.testing.assert_close(lx[:, :7], gz[:, :7], rtol=1e-10, atol=1e-8)
    torch.testing.assert_close(lu, gu, rtol=1e-10, atol=1e-8)
    assert 5 < int((d < 0.02).any(-1).sum()) < 40
    assert bool((torch.linalg.eigvalsh(lxx[:, 3:5, 3:5]) >= -1e-9).all())
    with pytest.raises(ValueError, match="d0"):
        CornerMargin(prob.running_ds, 0.06, 0.0)
    with pytest.raises(ValueError, match="corner_margin"):
        PushCostConfig(corner_margin=-1.0)


def test_face_switch_is_a_rotation_of_the_left_face():
    """Pushing face f equals pushing the left face of a slider turned by -θ_f (Appendix A.1.1)."""
    u = torch.zeros(2, dtype=D)
    ref = _state(0, 0.02, (0.05, 0.01), pose=(0.0, 0.0, 0.0))
    xd0 = (pusher_slider_step(ref, u, 1.0, P) - ref).numpy()
    for face in range(1, 4):
        th_f = face * math.pi / 2
        x = _state(face, 0.02, (0.05, 0.01), pose=(0.0, 0.0, -th_f))
        xd = (pusher_slider_step(x, u, 1.0, P) - x).numpy()
        np.testing.assert_allclose(xd[:2], xd0[:2], atol=1e-14)  # same world motion
        assert xd[2] == pytest.approx(xd0[2], abs=1e-14)
        np.testing.assert_allclose(xd[3:5], _rot(face) @ xd0[3:5], atol=1e-14)


def test_initial_state_is_separation():
    x0 = initial_state()
    assert x0[3] == pytest.approx(1.3 * TOUCH)
    assert int(pusher_slider_mode(x0, P)) == int(PushMode.SEPARATION)
    with pytest.raises(ValueError, match="alpha"):
        initial_state(alpha=-1.0)


@pytest.mark.parametrize("p", [1.0, 2.0, 3.0])
def test_knn_matches_sklearn(p):
    g = torch.Generator().manual_seed(3)
    keys = torch.randn(7, 3, generator=g, dtype=D)
    queries = torch.randn(20, 3, generator=g, dtype=D)
    idx, dist = knn_retrieve(keys, queries, k=3, p=p)
    nn = NearestNeighbors(n_neighbors=3, metric="minkowski", p=p).fit(keys.numpy())
    d_ref, i_ref = nn.kneighbors(queries.numpy())
    np.testing.assert_array_equal(idx.numpy(), i_ref)
    np.testing.assert_allclose(dist.numpy(), d_ref, rtol=1e-12)
    # Eq. (6.4) by brute force
    brute = [int(np.argmin([np.sum(np.abs(k - q) ** p) for k in keys.numpy()])) for q in queries.numpy()]
    np.testing.assert_array_equal(idx[:, 0].numpy(), brute)


def test_knn_bad_input():
    keys = torch.zeros(3, 3, dtype=D)
    with pytest.raises(ValueError, match="k must"):
        knn_retrieve(keys, torch.zeros(2, 3, dtype=D), k=4)
    with pytest.raises(ValueError, match="same d"):
        knn_retrieve(keys, torch.zeros(2, 2, dtype=D))
    with pytest.raises(ValueError, match="p must"):
        knn_retrieve(keys, torch.zeros(2, 3, dtype=D), p=0.5)
    with pytest.raises(ValueError, match="NaN"):
        knn_retrieve(keys, torch.full((2, 3), math.nan, dtype=D))


def test_soft_threshold_and_weights():
    u = torch.tensor([[-2.0, 0.3], [0.7, -0.1]], dtype=D)
    ul = torch.tensor([0.5, 0.5], dtype=D)
    ref = np.sign(u.numpy()) * np.maximum(np.abs(u.numpy()) - 0.5, 0.0)
    np.testing.assert_allclose(soft_threshold(u, ul).numpy(), ref)
    np.testing.assert_allclose(terminal_weights(0).numpy(), 1e6 * np.array([1, 1, 1, 10, 1e-5, 1e-3, 1e-3]))
    np.testing.assert_allclose(terminal_weights(3).numpy(), 1e6 * np.array([1, 1, 1, 1e-5, 10, 1e-3, 1e-3]))
    np.testing.assert_allclose(switch_weights(2).numpy(), 1e6 * np.array([1e-3, 1e-3, 1e-3, 1, 0, 0, 0]))
    np.testing.assert_allclose(switch_weights(1).numpy(), 1e6 * np.array([1e-3, 1e-3, 1e-3, 0, 1, 0, 0]))
    with pytest.raises(ValueError, match="face"):
        terminal_weights(4)
    with pytest.raises(ValueError, match="u_l"):
        PushCostConfig(u_l=(0.5, -1.0))


# ----------------------------------------------------------------------------- small demos
def _demo_from_velocities(vel, x0=None):
    """Demonstration whose pusher velocity follows ``vel (T, 2)`` (accelerations = differences)."""
    x = initial_state() if x0 is None else x0
    vel = torch.as_tensor(vel, dtype=D)
    xs, us = [x], []
    for t in range(vel.shape[0]):
        u = (vel[t] - x[5:7]) / 0.05
        x = pusher_slider_step(x, u, 0.05, P)
        xs.append(x)
        us.append(u)
    return PushDemo(torch.stack(xs), torch.stack(us), 0.05)


def _demos(T=24):
    straight = [[0.05, 0.0]] * (T - 2) + [[0.0, 0.0]] * 2
    # slide up along y first (separation), then push the left face above its centre
    offset = [[0.0, 0.03]] * 4 + [[0.06, 0.0]] * (T - 6) + [[0.0, 0.0]] * 2
    return [_demo_from_velocities(straight), _demo_from_velocities(offset)]


def test_contact_events_and_demo_validation():
    d0, d1 = _demos()
    ev = contact_events(d0.x)
    assert len(ev) == 1 and ev[0][1] == 0
    assert int(pusher_slider_mode(d0.x[ev[0][0] - 1], P)) == int(PushMode.SEPARATION)
    with pytest.raises(ValueError, match="one more step"):
        PushDemo(d0.x, d0.u[:-1])
    with pytest.raises(ValueError, match="share the horizon"):
        DemoGuidedPushing([d0, PushDemo(d1.x[:-1], d1.u[:-1])])


def test_costs_match_a_numpy_evaluation():
    """DS (6.6) and DC (6.7)-(6.10) costs of a trajectory, recomputed term by term in NumPy."""
    demos = _demos()
    prob = DemoGuidedPushing(demos)
    target = torch.tensor([[0.1, 0.02, 0.2]], dtype=D)
    z0 = prob.augment(initial_state(), target, torch.tensor([1]))
    g = torch.Generator().manual_seed(0)
    u = demos[1].u[None] + 0.05 * torch.randn(1, prob.T, 2, generator=g, dtype=D)
    from anticipatory.control.ilqr import rollout, trajectory_cost

    z = rollout(prob.dynamics, z0, u)
    J_ds = float(trajectory_cost(prob.cost_ds, prob.terminal, z, u))
    J_dc = float(trajectory_cost(prob.cost_dc, prob.terminal, z, u))
    x, un, dx, du = z[0, :, :7].numpy(), u[0].numpy(), demos[1].x.numpy(), demos[1].u.numpy()
    ev = contact_events(demos[1].x)
    QT = terminal_weights(ev[-1][1]).numpy()
    muT = np.concatenate([target[0].numpy(), dx[-1, 3:]])
    c_re = np.sum(QT * (muT - x[-1]) ** 2)
    cut = np.sign(un) * np.maximum(np.abs(un) - 0.5, 0)
    c_rg, c_bd = np.sum(un**2), np.sum(cut**2)
    c_sw = sum(np.sum(switch_weights(f).numpy() * (dx[t] - x[t]) ** 2) for t, f in ev)
    c_ve = 100 * np.sum((dx[:-1, 5:] - x[:-1, 5:]) ** 2)
    c_ac = 100 * np.sum((du - un) ** 2)
    assert J_ds == pytest.approx(c_re + c_rg + c_bd, rel=1e-12)
    assert J_dc == pytest.approx(c_re + c_rg + c_bd + c_sw + c_ve + c_ac, rel=1e-12)
    assert c_sw > 0 and c_ve > 0


#: Crocoddyl's DDP settings as used by anticipatory.experiments.pushing.ddp (10 step lengths, acceptance 0.1).
CROCODDYL = {"max_line_search": 10, "armijo": 0.1, "mu_init": 1e-9, "mu_max": 1e9}


@pytest.mark.parametrize("settings", [{}, CROCODDYL], ids=["default", "crocoddyl"])
@pytest.mark.parametrize("method", ["ddp", "ds", "dc", "ws"])
def test_each_variant_decreases_its_own_cost(method, settings):
    demos = _demos()
    targets = torch.tensor([[0.1, 0.01, 0.1], [0.08, 0.03, -0.3]], dtype=D)
    plan = plan_push(targets, demos, method, max_iter=4, **settings)
    for stage in plan.stages:
        costs = torch.stack([h["cost"] for h in stage.history])  # (iters+1, B)
        assert bool((costs[1:] <= costs[:-1] + 1e-9 * costs[:-1].abs()).all())  # monotone
        assert bool((costs[-1] < costs[0]).all())
    if method == "ws":  # the second stage starts at DC-DDP's controls, under DS-DDP's cost
        torch.testing.assert_close(plan.stages[1].u.shape, plan.stages[0].u.shape)
        assert len(plan.stages) == 2
    assert plan.x.shape == (2, 25, 7) and plan.K.shape == (2, 24, 2, 7)


def test_plan_is_batch_consistent():
    demos = _demos()
    targets = torch.tensor([[0.1, 0.01, 0.1], [0.08, 0.03, -0.3]], dtype=D)
    both = plan_push(targets, demos, "ds", max_iter=3)
    one = plan_push(targets[1:], demos, "ds", max_iter=3)
    assert int(both.demo_index[1]) == int(one.demo_index[0])
    torch.testing.assert_close(both.u[1], one.u[0], rtol=1e-6, atol=1e-8)


def test_plan_bad_input():
    demos = _demos()
    with pytest.raises(ValueError, match="method"):
        plan_push(torch.zeros(1, 3, dtype=D), demos, "mip")
    with pytest.raises(ValueError, match="targets"):
        plan_push(torch.zeros(1, 2, dtype=D), demos)
    with pytest.raises(ValueError, match="demo_index"):
        plan_push(torch.zeros(2, 3, dtype=D), demos, demo_index=torch.tensor([0]))


def test_trust_region_filter_switching():
    g = torch.Generator().manual_seed(1)
    x_hat = torch.randn(5, 7, generator=g, dtype=D)
    u_hat = torch.randn(5, 2, generator=g, dtype=D)
    K = torch.randn(5, 2, 7, generator=g, dtype=D)
    k = torch.randn(5, 2, generator=g, dtype=D)
    dx = torch.zeros(5, 7, dtype=D)
    dx[:, 0] = torch.tensor([0.001, 0.009, 0.011, 0.05, -0.02], dtype=D)
    u, inside = trust_region_control(x_hat + dx, x_hat, u_hat, K, k, radius=0.01)
    assert inside.tolist() == [True, True, False, False, False]
    for i in range(5):
        expect = u_hat[i] + k[i] + (0 if inside[i] else K[i] @ dx[i])  # Eq. (6.3) with the filter
        torch.testing.assert_close(u[i], expect)
    u0, in0 = trust_region_control(x_hat + dx, x_hat, u_hat, K, k, radius=0.0)  # plain (6.3)
    assert not in0.any()
    torch.testing.assert_close(u0, u_hat + (K @ dx.unsqueeze(-1)).squeeze(-1) + k)
    w = torch.tensor([0.0] + [1.0] * 6, dtype=D)  # a weight that ignores x: always inside
    assert trust_region_control(x_hat + dx, x_hat, u_hat, K, k, 0.01, weight=w)[1].all()
    with pytest.raises(ValueError, match="radius"):
        trust_region_control(x_hat, x_hat, u_hat, K, k, radius=-1.0)
    with pytest.raises(ValueError, match="shapes"):
        trust_region_control(x_hat, x_hat, u_hat, K[..., :6], k, radius=0.1)


def test_pose_errors_wrap():
    a, b = torch.tensor([0.0, 0.0, math.pi - 0.01], dtype=D), torch.tensor([0.0, 0.0, -math.pi + 0.01], dtype=D)
    e = pose_errors(a, b)
    assert float(e[2]) == pytest.approx(-0.02)
