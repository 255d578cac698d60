"""Probabilistic impedance controller (Eqs. 6.14-6.29) and baselines vs independent numpy code."""

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from anticipatory.control.robots.panda import PointMass
from anticipatory.lfd.impedance import (
    OriginalProMPController,
    ProbabilisticImpedanceController,
    StiffController,
    robot_dynamics,
)
from anticipatory.lfd.promp import ProMP

F64 = torch.float64


class TwoLink:
    """Planar 2-link arm (unit lengths, point masses at the tips), textbook M, Christoffel C, g."""

    m1, m2, l1, l2, g0 = 1.0, 0.7, 1.0, 0.8, 9.81

    def M_np(self, q):
        c2 = np.cos(q[1])
        a = (self.m1 + self.m2) * self.l1**2 + self.m2 * self.l2**2
        b = self.m2 * self.l1 * self.l2
        d = self.m2 * self.l2**2
        return np.array([[a + 2 * b * c2, d + b * c2], [d + b * c2, d]])

    def C_np(self, q, dq):
        h = self.m2 * self.l1 * self.l2 * np.sin(q[1])
        return np.array([[-h * dq[1], -h * (dq[0] + dq[1])], [h * dq[0], 0.0]])

    def g_np(self, q):
        g1 = (self.m1 + self.m2) * self.g0 * self.l1 * np.cos(q[0]) + self.m2 * self.g0 * self.l2 * np.cos(q[0] + q[1])
        return np.array([g1, self.m2 * self.g0 * self.l2 * np.cos(q[0] + q[1])])

    # the torch interface the controllers use: mass_matrix and bias only
    def mass_matrix(self, q):
        flat = q.detach().reshape(-1, 2).numpy()
        return torch.from_numpy(np.stack([self.M_np(x) for x in flat])).reshape(*q.shape, 2)

    def bias(self, q, dq):
        fq, fd = q.detach().reshape(-1, 2).numpy(), dq.detach().reshape(-1, 2).numpy()
        out = np.stack([self.C_np(a, b) @ b + self.g_np(a) for a, b in zip(fq, fd)])
        return torch.from_numpy(out).reshape(q.shape)


def np_phi(z, n, order, duration):
    h, c, eps = 1.0 / n**2, np.linspace(0, 1, n), 1e-4

    def f(x):
        b = np.exp(-((x - c) ** 2) / (2 * h))
        return b / b.sum()

    if order == 0:
        return f(z)
    if order == 1:
        return (f(z + eps) - f(z - eps)) / (2 * eps) / duration
    return (f(z + eps) - 2 * f(z) + f(z - eps)) / eps**2 / duration**2


def make_promp(D=2, M=6, N=16, seed=0, gmm=False, contexts=False, duration=2.0):
    rng = np.random.default_rng(seed)
    T = 80
    z = np.linspace(0, 1, T)
    base = np.stack([np.sin(2 * z + k) for k in range(D)], -1)
    s = rng.uniform(-1, 1, size=(N, 1))
    Y = base[None] + 0.1 * rng.normal(size=(N, 1, D)) * z[None, :, None] + 0.2 * s[:, :, None] * z[None, :, None] ** 2
    labels = None
    if gmm:
        Y[N // 2 :] += 0.5 * np.sin(np.pi * z)[None, :, None]
        labels = [0] * (N // 2) + [1] * (N - N // 2)
    p = ProMP(D, M, duration=duration).fit(
        torch.from_numpy(Y),
        contexts=torch.from_numpy(s) if contexts else None,
        weight_model="gmm" if gmm else "gaussian",
        labels=labels,
    )
    return p


def np_proposed(mu, S, pi, q, dq, z, n, Kp, Kd, sq, sdq, Mq, Cq, gq, duration):
    """Eqs. 6.16-6.21, 6.24-6.25 in the information form (an independent derivation)."""
    D = len(q)
    Phi = np.kron(np_phi(z, n, 0, duration)[None], np.eye(D))
    dPhi = np.kron(np_phi(z, n, 1, duration)[None], np.eye(D))
    ddPhi = np.kron(np_phi(z, n, 2, duration)[None], np.eye(D))
    Psi = np.concatenate([Phi, dPhi])
    Sy = np.block([[sq * np.eye(D), np.zeros((D, D))], [np.zeros((D, D)), sdq * np.eye(D)]])
    y = np.concatenate([q, dq])
    A = Kp @ Phi + (Cq + Kd) @ dPhi + Mq @ ddPhi
    b = -Kp @ q - Kd @ dq + gq
    out = []
    for k in range(len(pi)):
        Sinv = np.linalg.inv(S[k])
        Swy = np.linalg.inv(Sinv + Psi.T @ np.linalg.inv(Sy) @ Psi)
        mwy = Swy @ (Sinv @ mu[k] + Psi.T @ np.linalg.inv(Sy) @ y)
        u = A @ mwy + b
        Kt = Kp - A @ Swy @ Phi.T / sq
        Dt = Kd - A @ Swy @ dPhi.T / sdq
        # Eq. (6.20) form of the same mean
        u620 = -Kt @ (q - Phi @ mu[k]) - Dt @ (dq - dPhi @ mu[k]) + Mq @ ddPhi @ mu[k] + Cq @ dPhi @ mu[k] + gq
        ll = np.log(pi[k]) + multivariate_normal(Psi @ mu[k], Sy + Psi @ S[k] @ Psi.T).logpdf(y)
        out.append((u, u620, A @ Swy @ A.T, Kt, Dt, ll))
    lls = np.array([o[-1] for o in out])
    gam = np.exp(lls - np.logaddexp.reduce(lls))
    return out, gam


@pytest.mark.parametrize("gmm", [False, True])
def test_proposed_vs_numpy(gmm):
    p = make_promp(gmm=gmm)
    robot = TwoLink()
    sq, sdq = 1e-2, 1e-1
    ctl = ProbabilisticImpedanceController(p, robot, 50.0, 3 * 50**0.5, sq, sdq)
    q, dq = np.array([0.3, 0.5]), np.array([0.2, -0.4])
    t = 0.7  # seconds; duration 2 -> phase 0.35
    out = ctl(torch.from_numpy(q), torch.from_numpy(dq), t)
    ref, gam = np_proposed(
        p.means.numpy(),
        p.covs.numpy(),
        p.log_weights.exp().numpy(),
        q,
        dq,
        0.35,
        6,
        50 * np.eye(2),
        3 * 50**0.5 * np.eye(2),
        sq,
        sdq,
        robot.M_np(q),
        robot.C_np(q, dq),
        robot.g_np(q),
        2.0,
    )
    np.testing.assert_allclose(out.beliefs.numpy(), gam, atol=1e-8)
    for k, (u, u620, ucov, Kt, Dt, _) in enumerate(ref):
        np.testing.assert_allclose(out.u_modes[k].numpy(), u, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(out.u_modes[k].numpy(), u620, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(out.u_cov_modes[k].numpy(), ucov, rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(out.K_modes[k].numpy(), Kt, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(out.D_modes[k].numpy(), Dt, rtol=1e-5, atol=1e-5)
    k = int(np.argmax(gam))
    assert int(out.mode) == k
    np.testing.assert_allclose(out.u.numpy(), ref[k][0], rtol=1e-5, atol=1e-5)


def test_context_beliefs_vs_numpy():
    p = make_promp(gmm=True, contexts=True)
    robot = PointMass(2, 2.0)
    sq, sdq = 1e-2, 1e-1
    ctl = ProbabilisticImpedanceController(p, robot, 100.0, 30.0, sq, sdq)
    q, dq, s = np.array([0.1, 0.9]), np.array([0.5, 0.1]), np.array([0.4])
    out = ctl(torch.from_numpy(q), torch.from_numpy(dq), 1.2, torch.from_numpy(s))
    mu, S, pi = p.means.numpy(), p.covs.numpy(), p.log_weights.exp().numpy()
    # Eq. (6.29): condition each joint [s, w] component on s, weight by π̃ N(s | μ_s, Σ_s)
    mws, Sws, pis = [], [], []
    for k in range(2):
        G = S[k][1:, :1] @ np.linalg.inv(S[k][:1, :1])
        mws.append(mu[k][1:] + G @ (s - mu[k][:1]))
        Sws.append(S[k][1:, 1:] - G @ S[k][:1, 1:])
        pis.append(pi[k] * multivariate_normal(mu[k][:1], S[k][:1, :1]).pdf(s))
    pis = np.array(pis) / np.sum(pis)
    ref, gam = np_proposed(
        np.array(mws),
        np.array(Sws),
        pis,
        q,
        dq,
        0.6,
        6,
        100 * np.eye(2),
        30 * np.eye(2),
        sq,
        sdq,
        2 * np.eye(2),
        np.zeros((2, 2)),
        np.zeros(2),
        2.0,
    )
    np.testing.assert_allclose(out.beliefs.numpy(), gam, atol=1e-8)
    for k in range(2):
        np.testing.assert_allclose(out.u_modes[k].numpy(), ref[k][0], rtol=1e-5, atol=1e-5)


def test_small_weight_variance_gives_deterministic_tracking_law():
    p = make_promp()
    p.covs = p.covs * 1e-12  # Σ_w -> 0: p(w | y) -> δ(w - μ_w)
    robot = TwoLink()
    Kp, Kd = 80.0, 20.0
    ctl = ProbabilisticImpedanceController(p, robot, Kp, Kd, 1e-5, 1e-3)
    q, dq = np.array([0.3, -0.2]), np.array([0.1, 0.2])
    out = ctl(torch.from_numpy(q), torch.from_numpy(dq), 0.5)
    w = p.means[0].numpy()
    Phi = [np.kron(np_phi(0.25, 6, o, 2.0)[None], np.eye(2)) for o in range(3)]
    qd, dqd, ddqd = (P @ w for P in Phi)
    # Eq. (6.14)
    u = -Kp * (q - qd) - Kd * (dq - dqd) + robot.M_np(q) @ ddqd + robot.C_np(q, dq) @ dqd + robot.g_np(q)
    np.testing.assert_allclose(out.u.numpy(), u, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out.K.numpy(), Kp * np.eye(2), atol=1e-6)
    np.testing.assert_allclose(out.D.numpy(), Kd * np.eye(2), atol=1e-6)
    # the stiff controller is exactly that law
    st = StiffController(p, robot, Kp, Kd)(torch.from_numpy(q), torch.from_numpy(dq), 0.5)
    np.testing.assert_allclose(st.u.numpy(), u, rtol=1e-5, atol=1e-5)


def test_zero_tolerance_limit_equals_original_controller():
    """σ_q, σ_q̇ -> 0: the proposed controller's action becomes E[q̈ | y] through inverse dynamics,
    which is the original controller's law as dt -> 0 (Section 6.2.3, Fig. 6.6 left)."""
    p = make_promp()
    robot = TwoLink()
    q = p.trajectory_distribution(0.4).mean.numpy()[:2] + np.array([0.02, -0.01])
    dq = p.trajectory_distribution(0.4).mean.numpy()[2:] + np.array([0.05, 0.03])
    args = (torch.from_numpy(q), torch.from_numpy(dq), 0.8)
    prop = ProbabilisticImpedanceController(p, robot, 500.0, 3 * 500**0.5, 1e-12, 1e-12)(*args)
    orig = OriginalProMPController(p, robot, dt=1e-6)(*args)
    # independent numpy: exact conditioning of w on y = Ψ w
    mu, S = p.means[0].numpy(), p.covs[0].numpy()
    Phi = [np.kron(np_phi(0.4, 6, o, 2.0)[None], np.eye(2)) for o in range(3)]
    Psi = np.concatenate(Phi[:2])
    wy = mu + S @ Psi.T @ np.linalg.solve(Psi @ S @ Psi.T, np.concatenate([q, dq]) - Psi @ mu)
    u = robot.M_np(q) @ Phi[2] @ wy + robot.C_np(q, dq) @ dq + robot.g_np(q)
    np.testing.assert_allclose(prop.u.numpy(), u, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(orig.u.numpy(), u, rtol=1e-3, atol=1e-3)


def test_original_controller_vs_numpy():
    p = make_promp(gmm=True)
    robot = TwoLink()
    dt = 1e-2
    q, dq = np.array([0.4, 0.1]), np.array([-0.3, 0.6])
    out = OriginalProMPController(p, robot, dt=dt)(torch.from_numpy(q), torch.from_numpy(dq), 0.9)
    z, z2 = 0.45, 0.45 + dt / 2.0
    Phi = [np.kron(np_phi(z, 6, o, 2.0)[None], np.eye(2)) for o in range(3)]
    Psi = np.concatenate(Phi[:2])
    Psi2 = np.concatenate([np.kron(np_phi(z2, 6, o, 2.0)[None], np.eye(2)) for o in range(2)])
    dPsi = np.concatenate(Phi[1:])
    Ac = np.block([[np.zeros((2, 2)), np.eye(2)], [np.zeros((2, 4))]])
    Bc = np.concatenate([np.zeros((2, 2)), np.eye(2)])
    y = np.concatenate([q, dq])
    for k in range(2):
        mu, S = p.means[k].numpy(), p.covs[k].numpy()
        St, St2, Ct = Psi @ S @ Psi.T, Psi2 @ S @ Psi2.T, Psi @ S @ Psi2.T
        Ss = (St2 - Ct.T @ np.linalg.inv(St) @ Ct) / dt
        BK = (dPsi @ S @ Psi.T - Ac @ St - 0.5 * Ss) @ np.linalg.inv(St)
        K = np.linalg.pinv(Bc) @ BK
        k_ = np.linalg.pinv(Bc) @ (dPsi @ mu - (Ac + Bc @ K) @ Psi @ mu)
        u = robot.M_np(q) @ (K @ y + k_) + robot.C_np(q, dq) @ dq + robot.g_np(q)
        np.testing.assert_allclose(out.u_modes[k].numpy(), u, rtol=1e-5, atol=1e-4)


def test_batch_equals_loop_and_gradcheck():
    p = make_promp(gmm=True, contexts=True)
    robot = PointMass(2, 1.0)
    ctl = ProbabilisticImpedanceController(p, robot, 100.0, 30.0, 1e-3, 1e-2)
    g = torch.Generator().manual_seed(0)
    q, dq = torch.randn(4, 2, generator=g, dtype=F64), torch.randn(4, 2, generator=g, dtype=F64)
    t = torch.tensor([0.1, 0.5, 1.0, 1.9], dtype=F64)
    s = torch.rand(4, 1, generator=g, dtype=F64)
    out = ctl(q, dq, t, s)
    for i in range(4):
        o = ctl(q[i], dq[i], float(t[i]), s[i])
        np.testing.assert_allclose(out.u[i].numpy(), o.u.numpy(), rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(out.K[i].numpy(), o.K.numpy(), rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(out.beliefs[i].numpy(), o.beliefs.numpy(), atol=1e-12)
    for cls in (StiffController, OriginalProMPController):
        c = cls(p, robot, 100.0, 30.0, 1e-3, 1e-2)
        ob = c(q, dq, t, s)
        for i in range(4):
            np.testing.assert_allclose(ob.u[i].numpy(), c(q[i], dq[i], float(t[i]), s[i]).u.numpy(), rtol=1e-9)

    means0 = p.means.clone()

    def action(means, sv):
        p.means = means
        return ctl(q[:2], dq[:2], t[:2], sv).u_modes

    assert torch.autograd.gradcheck(action, (means0.clone().requires_grad_(True), s[:2].clone().requires_grad_(True)))
    p.means = means0


def test_polarised_coriolis_matrix_panda():
    from anticipatory.control.robots.panda import Panda

    robot = Panda()
    rng = np.random.default_rng(0)
    q = torch.from_numpy(robot.q_neutral.numpy() + 0.2 * rng.normal(size=7))
    dq = torch.from_numpy(rng.normal(size=7))
    M, C, g = robot_dynamics(robot, q, dq)
    np.testing.assert_allclose((C @ dq).numpy(), robot.coriolis(q, dq).numpy(), atol=1e-9)
    np.testing.assert_allclose(g.numpy(), robot.gravity(q).numpy(), atol=1e-12)
    # Christoffel C: Ṁ − 2C is skew-symmetric (Ṁ by central differences along q̇)
    eps = 1e-6
    Md = (robot.mass_matrix(q + eps * dq) - robot.mass_matrix(q - eps * dq)) / (2 * eps)
    N = (Md - 2 * C).numpy()
    np.testing.assert_allclose(N + N.T, 0.0, atol=1e-6)


def test_polarised_coriolis_two_link():
    robot = TwoLink()
    q, dq = torch.tensor([0.3, 0.8], dtype=F64), torch.tensor([0.5, -1.2], dtype=F64)
    M, C, g = robot_dynamics(robot, q, dq)
    np.testing.assert_allclose(C.numpy(), robot.C_np(q.numpy(), dq.numpy()), atol=1e-12)
    np.testing.assert_allclose(g.numpy(), robot.g_np(q.numpy()), atol=1e-12)


def test_bad_input():
    p = make_promp(contexts=True)
    robot = PointMass(2)
    with pytest.raises(TypeError, match="promp"):
        ProbabilisticImpedanceController("x", robot, 1.0, 1.0)
    with pytest.raises(ValueError, match="stiffness"):
        ProbabilisticImpedanceController(p, robot, torch.eye(3, dtype=F64), 1.0)
    with pytest.raises(ValueError, match="sigma_q"):
        ProbabilisticImpedanceController(p, robot, 1.0, 1.0, sigma_q=-torch.eye(2, dtype=F64))
    ctl = ProbabilisticImpedanceController(p, robot, 1.0, 1.0)
    z = torch.zeros(2, dtype=F64)
    with pytest.raises(ValueError, match="context"):
        ctl(z, z, 0.1)
    with pytest.raises(ValueError, match="q must have shape"):
        ctl(torch.zeros(3, dtype=F64), z, 0.1, torch.zeros(1, dtype=F64))
    with pytest.raises(ValueError, match="NaN"):
        ctl(z * float("nan"), z, 0.1, torch.zeros(1, dtype=F64))
    with pytest.raises(ValueError, match="dt"):
        OriginalProMPController(p, robot, dt=0.0)


def test_student_t_weight_model_is_moment_matched():
    """BGMM ProMP: the controller uses the context-conditioned Student-t mixture moment-matched to
    a Gaussian mixture (covariance ν/(ν−2)·scale, Section 7.3.2), checked against numpy."""
    from anticipatory.lfd.bgmm import BayesianGMM

    rng = np.random.default_rng(3)
    N, T, M = 14, 60, 5
    z = np.linspace(0, 1, T)
    s = rng.uniform(-1, 1, size=(N, 1))
    Y = np.stack([np.sin(2 * z), np.cos(z)], -1)[None] + 0.3 * s[:, :, None] * z[None, :, None]
    Y = Y + 0.05 * rng.normal(size=(N, 1, 2))
    p = ProMP(2, M, duration=2.0).fit(
        torch.from_numpy(Y), contexts=torch.from_numpy(s), weight_model="bgmm", n_components=2, seed=0
    )
    robot = PointMass(2, 1.0)
    sq, sdq = 1e-2, 1e-1
    ctl = ProbabilisticImpedanceController(p, robot, 100.0, 30.0, sq, sdq)
    q, dq, sv = np.array([0.2, 0.9]), np.array([0.3, -0.1]), np.array([0.25])
    out = ctl(torch.from_numpy(q), torch.from_numpy(dq), 0.6, torch.from_numpy(sv))
    X = torch.from_numpy(np.concatenate([s, p.weights_from_trajectories(torch.from_numpy(Y)).numpy()], 1))
    cond = BayesianGMM(2, random_state=0).fit(X).condition(torch.from_numpy(sv), [0])
    nu = cond.df.numpy()
    covs = (nu / (nu - 2))[:, None, None] * cond.scale.numpy()
    ref, gam = np_proposed(
        cond.loc.numpy(),
        covs,
        cond.weights.numpy(),
        q,
        dq,
        0.3,
        M,
        100 * np.eye(2),
        30 * np.eye(2),
        sq,
        sdq,
        np.eye(2),
        np.zeros((2, 2)),
        np.zeros(2),
        2.0,
    )
    np.testing.assert_allclose(out.beliefs.numpy(), gam, atol=1e-8)
    for k in range(len(gam)):
        np.testing.assert_allclose(out.u_modes[k].numpy(), ref[k][0], rtol=1e-5, atol=1e-5)
