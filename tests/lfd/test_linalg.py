import numpy as np
import pytest
import torch

from anticipatory.lfd.linalg import (
    block_diag,
    cho_solve,
    kron_eye,
    logdet_chol,
    mahalanobis_sq,
    safe_cholesky,
)


def _spd(n, batch=(), seed=0):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(*batch, n, n, dtype=torch.float64, generator=g)
    return A @ A.transpose(-1, -2) + n * torch.eye(n, dtype=torch.float64)


def test_safe_cholesky_matches_numpy():
    S = _spd(5, (3,))
    L = safe_cholesky(S)
    np.testing.assert_allclose(L.numpy(), np.linalg.cholesky(S.numpy()), atol=1e-12)


def test_safe_cholesky_jitters_singular_psd():
    v = torch.tensor([[1.0], [2.0], [3.0]], dtype=torch.float64)
    S = v @ v.T  # rank 1, PSD
    L = safe_cholesky(S)
    assert torch.allclose(L @ L.T, S, atol=1e-6)


def test_safe_cholesky_rejects_indefinite():
    S = torch.diag(torch.tensor([1.0, -1.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="my_cov is not positive definite"):
        safe_cholesky(S, name="my_cov")
    with pytest.raises(ValueError, match="NaN"):
        safe_cholesky(torch.full((2, 2), float("nan"), dtype=torch.float64))
    with pytest.raises(ValueError, match="square"):
        safe_cholesky(torch.ones(2, 3, dtype=torch.float64))


def test_solves_and_quadratic_forms_vs_numpy():
    S = _spd(4, (2,), seed=1)
    L = safe_cholesky(S)
    b = torch.randn(2, 4, 3, dtype=torch.float64)
    x = torch.randn(2, 4, dtype=torch.float64)
    Sn = S.numpy()
    np.testing.assert_allclose(cho_solve(L, b).numpy(), np.linalg.solve(Sn, b.numpy()), atol=1e-12)
    ref = np.einsum("bi,bij,bj->b", x.numpy(), np.linalg.inv(Sn), x.numpy())
    np.testing.assert_allclose(mahalanobis_sq(L, x).numpy(), ref, rtol=1e-12)
    np.testing.assert_allclose(logdet_chol(L).numpy(), np.linalg.slogdet(Sn)[1], rtol=1e-12)


def test_block_diag_and_kron_eye_vs_scipy_numpy():
    from scipy.linalg import block_diag as sp_block_diag

    a = torch.randn(2, 2, 3, dtype=torch.float64)
    b = torch.randn(2, 1, 2, dtype=torch.float64)
    out = block_diag(a, b)
    for i in range(2):
        np.testing.assert_array_equal(out[i].numpy(), sp_block_diag(a[i].numpy(), b[i].numpy()))
    M = torch.randn(3, 2, dtype=torch.float64)
    np.testing.assert_array_equal(kron_eye(M, 4).numpy(), np.kron(M.numpy(), np.eye(4)))
