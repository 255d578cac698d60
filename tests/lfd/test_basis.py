"""RBF basis (Eqs. 6.11, 6.13) against a numpy reference and finite differences."""

import numpy as np
import pytest
import torch

from anticipatory.lfd.basis import RBFBasis, block_basis, width_from_steps


def np_basis(z, n, h, normalized=True):
    c = np.linspace(0, 1, n)
    b = np.exp(-((z[:, None] - c[None]) ** 2) / (2 * h))
    return b / b.sum(1, keepdims=True) if normalized else b


@pytest.mark.parametrize("normalized", [True, False])
def test_values_match_numpy(normalized):
    basis = RBFBasis(7, width=0.02, normalized=normalized)
    z = np.linspace(-0.1, 1.1, 31)
    ref = np_basis(z, 7, 0.02, normalized)
    out = basis(torch.from_numpy(z)).numpy()
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-14)
    if normalized:
        np.testing.assert_allclose(out.sum(1), 1.0, atol=1e-13)


@pytest.mark.parametrize("normalized", [True, False])
@pytest.mark.parametrize("duration", [1.0, 2.5])
def test_time_derivatives_vs_finite_differences(normalized, duration):
    n, h = 9, 1.0 / 81
    basis = RBFBasis(n, width=h, normalized=normalized, duration=duration)
    z = np.linspace(0.0, 1.0, 23)
    eps = 1e-5
    # d/dt = (1/duration) d/dz; central differences of the numpy reference
    d1 = (np_basis(z + eps, n, h, normalized) - np_basis(z - eps, n, h, normalized)) / (2 * eps) / duration
    d2 = (
        (np_basis(z + eps, n, h, normalized) - 2 * np_basis(z, n, h, normalized) + np_basis(z - eps, n, h, normalized))
        / eps**2
        / duration**2
    )
    phi, dphi, ddphi = basis.derivatives(torch.from_numpy(z))
    np.testing.assert_allclose(dphi.numpy(), d1, rtol=1e-6, atol=1e-6 * np.abs(d1).max())
    np.testing.assert_allclose(ddphi.numpy(), d2, rtol=1e-3, atol=1e-4 * np.abs(d2).max())
    np.testing.assert_allclose(basis(torch.from_numpy(z), order=1).numpy(), dphi.numpy())


def test_default_width_is_section_741():
    # h = ((T-1)/N)^2 time steps <=> 1/N^2 in phase units
    T, N = 101, 20
    assert RBFBasis(N).width == pytest.approx(width_from_steps(((T - 1) / N) ** 2, T))
    assert RBFBasis(N).width == pytest.approx(1.0 / N**2)


def test_block_is_kron():
    basis = RBFBasis(5)
    z = torch.linspace(0, 1, 4, dtype=torch.float64)
    phi = basis(z)
    blk = block_basis(phi, 3)
    assert blk.shape == (4, 3, 15)
    for t in range(4):
        np.testing.assert_allclose(blk[t].numpy(), np.kron(phi[t].numpy()[None], np.eye(3)))
    # Phi = Phi1d ⊗ I_D over all time steps
    full = blk.reshape(12, 15).numpy()
    np.testing.assert_allclose(full, np.kron(phi.numpy(), np.eye(3)))


def test_matrix_and_dtype():
    basis = RBFBasis(4)
    m = basis.matrix(10, dtype=torch.float32)
    assert m.shape == (10, 4) and m.dtype == torch.float32
    np.testing.assert_allclose(m.numpy(), np_basis(np.linspace(0, 1, 10), 4, 1 / 16), rtol=1e-5)


def test_gradcheck_phase():
    basis = RBFBasis(6, width=0.05, duration=1.7)
    z = torch.rand(5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: torch.cat(basis.derivatives(x), -1), (z,))


def test_bad_input():
    with pytest.raises(ValueError, match="n_basis"):
        RBFBasis(0)
    with pytest.raises(ValueError, match="width"):
        RBFBasis(3, width=-1.0)
    with pytest.raises(ValueError, match="duration"):
        RBFBasis(3, duration=0.0)
    with pytest.raises(ValueError, match="NaN"):
        RBFBasis(3)(torch.tensor([float("nan")], dtype=torch.float64))
    with pytest.raises(ValueError, match="order"):
        RBFBasis(3)(0.5, order=3)
    with pytest.raises(TypeError, match="floating"):
        RBFBasis(3)(torch.tensor([1]))
    with pytest.raises(ValueError, match="n_steps"):
        width_from_steps(1.0, 1)
