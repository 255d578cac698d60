"""Trainable wrappers: fitted values load exactly, state dicts round-trip, gradients are right."""

import io

import numpy as np
import pytest
import torch

from anticipatory.control.dynamics import double_integrator
from anticipatory.lfd.poe import LQTExpert, PoEPolicy
from anticipatory.lfd.policies import BGMMPolicy
from anticipatory.lfd.promp import ProMP
from anticipatory.lfd.trainable import (
    LogCholesky,
    PSDSquareRoot,
    TrainableBGMMPolicy,
    TrainableLQTExpert,
    TrainablePoEPolicy,
    TrainableProMP,
    gaussian_kl,
)

D = torch.float64


def _demos(n=10, T=30, seed=0):
    g = torch.Generator().manual_seed(seed)
    z = torch.linspace(0, 1, T, dtype=D)
    a = 1 + 0.2 * torch.randn(n, 1, 1, generator=g, dtype=D)
    base = torch.stack([torch.sin(torch.pi * z), z**2], -1)  # (T, 2)
    return a * base + 0.01 * torch.randn(n, T, 2, generator=g, dtype=D)


def _roundtrip(module):
    buf = io.BytesIO()
    torch.save(module.state_dict(), buf)
    buf.seek(0)
    return torch.load(buf, weights_only=True)


@pytest.mark.parametrize("weight_model", ["gaussian", "gmm", "bgmm"])
def test_promp_loads_fitted_values_and_round_trips(weight_model):
    promp = ProMP(2, 6).fit(_demos(), weight_model=weight_model, n_components=2, seed=0)
    tp = TrainableProMP(promp)
    names = {n for n, _ in tp.named_parameters()}
    assert names == {"means", "logits", "parametrizations.covs.original"}
    p2 = tp.promp()
    torch.testing.assert_close(p2.means, promp.means)
    torch.testing.assert_close(p2.covs, promp.covs, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(p2.log_weights, promp.log_weights - torch.logsumexp(promp.log_weights, -1))
    torch.testing.assert_close(tp(30), promp.mean_trajectory(30))
    Y = _demos(seed=3)
    torch.testing.assert_close(p2.log_likelihood(Y), promp.log_likelihood(Y), rtol=1e-8, atol=1e-8)
    tp3 = TrainableProMP.from_state_dict(_roundtrip(tp))
    torch.testing.assert_close(tp3(30), tp(30))
    torch.testing.assert_close(tp3.covs, tp.covs)
    assert tp3.n_context == 0 and tp3.promp().weight_model.value == weight_model


def test_promp_with_contexts_conditioning_is_differentiable_and_matches_fd():
    Y = _demos(12)
    S = torch.linspace(0, 1, 12, dtype=D)[:, None]
    promp = ProMP(2, 5).fit(Y + S[:, :, None], contexts=S)
    tp = TrainableProMP(promp)
    s = torch.tensor([[0.4]], dtype=D)

    def loss():
        return (tp.promp().condition_on_context(s).mean_trajectory(20) ** 2).sum()

    val = loss()
    (g,) = torch.autograd.grad(val, tp.means)
    v = torch.randn(tp.means.shape, generator=torch.Generator().manual_seed(0), dtype=D)
    eps = 1e-6
    with torch.no_grad():
        tp.means += eps * v
        up = loss()
        tp.means -= 2 * eps * v
        dn = loss()
        tp.means += eps * v
    fd = (up - dn) / (2 * eps)
    assert float((g * v).sum()) == pytest.approx(float(fd), rel=1e-6)


def test_promp_adam_step_reduces_a_viapoint_loss_and_covariances_stay_spd():
    promp = ProMP(2, 6).fit(_demos(), weight_model="gmm", n_components=2)
    tp = TrainableProMP(promp)
    opt = torch.optim.Adam(tp.parameters(), lr=0.05)
    target = torch.tensor([0.2, 0.9], dtype=D)

    def loss():
        return ((tp(30)[15] - target) ** 2).sum()

    l0 = float(loss().detach())
    for _ in range(30):
        opt.zero_grad()
        loss().backward()
        opt.step()
    assert float(loss()) < 0.5 * l0
    assert bool((torch.linalg.eigvalsh(tp.covs) > 0).all())


def test_to_float32_and_back():
    tp = TrainableProMP(ProMP(2, 4).fit(_demos()))
    m64 = tp(10)
    tp32 = tp.to(torch.float32)
    assert tp32.means.dtype == torch.float32 and tp32.covs.dtype == torch.float32
    out = tp32(10)
    assert out.dtype == torch.float32
    np.testing.assert_allclose(out.detach().numpy(), m64.detach().numpy(), rtol=1e-5, atol=1e-6)


def test_parametrizations_invert_and_are_spd():
    g = torch.Generator().manual_seed(0)
    X = torch.randn(3, 4, 4, generator=g, dtype=D)
    C = LogCholesky()(X)
    assert bool((torch.linalg.eigvalsh(C) > 0).all())
    torch.testing.assert_close(LogCholesky()(LogCholesky().right_inverse(C)), C)
    M = torch.diag(torch.tensor([1.0, 0.0, 2.0], dtype=D))  # singular PSD: allowed
    torch.testing.assert_close(PSDSquareRoot()(PSDSquareRoot().right_inverse(M)), M, atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="positive semi-definite"):
        PSDSquareRoot().right_inverse(-M - torch.eye(3, dtype=D))


def test_gaussian_kl_against_numpy_closed_form():
    g = torch.Generator().manual_seed(1)
    A0, A1 = torch.randn(3, 3, generator=g, dtype=D), torch.randn(3, 3, generator=g, dtype=D)
    C0, C1 = A0 @ A0.T + 0.5 * torch.eye(3, dtype=D), A1 @ A1.T + 0.5 * torch.eye(3, dtype=D)
    m0, m1 = torch.randn(3, generator=g, dtype=D), torch.randn(3, generator=g, dtype=D)
    c0, c1, a, b = C0.numpy(), C1.numpy(), m0.numpy(), m1.numpy()
    ref = 0.5 * (np.trace(np.linalg.solve(c1, c0)) + (b - a) @ np.linalg.solve(c1, b - a) - 3
                 + np.log(np.linalg.det(c1) / np.linalg.det(c0)))  # fmt: skip
    assert float(gaussian_kl(m0, C0, m1, C1)) == pytest.approx(ref, rel=1e-10)
    assert float(gaussian_kl(m0, C0, m0, C0)) == pytest.approx(0.0, abs=1e-12)


def _policy_data(seed=0):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(200, 2, generator=g, dtype=D) * 2 - 1
    U = -1.5 * X[:, :1] + 0.5 * X[:, 1:] + 0.05 * torch.randn(200, 1, generator=g, dtype=D)
    return X, U


def test_bgmm_policy_wrapper_matches_and_round_trips():
    X, U = _policy_data()
    pol = BGMMPolicy.fit(X, U, n_components=3, random_state=0)
    tp = TrainableBGMMPolicy(pol)
    x = torch.tensor([[0.1, -0.3], [0.5, 0.5]], dtype=D)
    torch.testing.assert_close(tp.mean(x), pol.mean(x), rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(tp.gmm(x).covariance if hasattr(tp.gmm(x), "covariance") else tp.gmm(x).cov,
                               pol.gmm(x).cov, rtol=1e-8, atol=1e-10)  # fmt: skip
    assert {n for n, _ in tp.named_parameters()} == {"loc", "logits", "parametrizations.scale.original"}
    tp2 = TrainableBGMMPolicy.from_state_dict(_roundtrip(tp))
    torch.testing.assert_close(tp2.mean(x), tp.mean(x))
    # Gradient of the action w.r.t. the locations vs a central difference.
    (g,) = torch.autograd.grad(tp.mean(x).sum(), tp.loc)
    v = torch.randn(tp.loc.shape, generator=torch.Generator().manual_seed(2), dtype=D)
    eps = 1e-6
    with torch.no_grad():
        tp.loc += eps * v
        up = tp.mean(x).sum()
        tp.loc -= 2 * eps * v
        dn = tp.mean(x).sum()
        tp.loc += eps * v
    assert float((g * v).sum()) == pytest.approx(float((up - dn) / (2 * eps)), rel=1e-6)
    lp = tp.log_prob(X[:5], U[:5])
    torch.testing.assert_close(lp, pol.bgmm.predictive().log_prob(torch.cat([X[:5], U[:5]], -1)))


def test_lqt_expert_and_poe_match_the_fitted_modules():
    A, B = double_integrator(1, 0.1)
    Q = torch.diag(torch.tensor([10.0, 0.0], dtype=D))
    R = 0.1 * torch.eye(1, dtype=D)
    target = torch.tensor([0.5, 0.0], dtype=D)
    ref = LQTExpert(A, B, Q, R, target, temperature=2.0)
    te = TrainableLQTExpert(A, B, Q, R, target, temperature=2.0)
    x = torch.tensor([[0.1, -0.3], [0.5, 0.5]], dtype=D)
    torch.testing.assert_close(te.mean(x), ref.mean(x), rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(te.distribution(x).cov, ref.distribution(x).cov, rtol=1e-9, atol=1e-12)
    te2 = TrainableLQTExpert.from_state_dict(_roundtrip(te))
    torch.testing.assert_close(te2.mean(x), te.mean(x))
    X, U = _policy_data()
    pol = BGMMPolicy.fit(X, U, n_components=3, random_state=0)
    poe_ref = PoEPolicy(pol, ref)
    poe = TrainablePoEPolicy(pol, te)
    torch.testing.assert_close(poe.mean(x), poe_ref.mean(x), rtol=1e-8, atol=1e-10)
    # The target is a parameter: d mean / d target by autograd vs a central difference.
    (g,) = torch.autograd.grad(poe.mean(x).sum(), te.target)
    eps = 1e-6
    fd = []
    for i in range(2):
        with torch.no_grad():
            te.target[i] += eps
            up = poe.mean(x).sum()
            te.target[i] -= 2 * eps
            dn = poe.mean(x).sum()
            te.target[i] += eps
        fd.append(float((up - dn) / (2 * eps)))
    np.testing.assert_allclose(g.numpy(), fd, rtol=1e-6, atol=1e-9)


def test_bad_inputs():
    with pytest.raises(ValueError, match="fitted"):
        TrainableProMP(ProMP(2, 4))
    with pytest.raises(TypeError, match="promp must be a ProMP"):
        TrainableProMP("x")
    with pytest.raises(TypeError, match="policy must be a BGMMPolicy"):
        TrainableBGMMPolicy(None)
    A, B = double_integrator(1, 0.1)
    with pytest.raises(ValueError, match="temperature"):
        TrainableLQTExpert(A, B, torch.eye(2, dtype=D), torch.eye(1, dtype=D), torch.zeros(2, dtype=D), 0.0)
