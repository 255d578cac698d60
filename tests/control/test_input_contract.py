"""Mixed dtypes and NaN inputs give clear errors naming the argument (issue 14, item 7)."""

import math

import pytest
import torch

from anticipatory.control.dynamics import double_integrator
from anticipatory.control.lqt import batch_lqt
from anticipatory.control.sls import esls
from anticipatory.control.sls.admm import lqt_admm

f64 = torch.float64
T = 5


@pytest.fixture
def lq():
    A, B = double_integrator(1, 0.1, dtype=f64)
    return A, B, torch.eye(2 * T, dtype=f64), torch.eye(T, dtype=f64), torch.zeros(T, 2, dtype=f64)


@pytest.mark.parametrize("which", ["A", "Q", "x_d"])
def test_esls_mixed_dtypes_name_the_arguments(lq, which):
    A, B, Q, R, xd = lq
    kw = {"A": A, "Q": Q, "x_d": xd}
    kw[which] = kw[which].float()
    with pytest.raises(TypeError, match=rf"{which} torch.float32"):
        esls(kw["A"], B, kw["Q"], R, x_d=kw["x_d"], horizon=T)
    esls(A, B, Q, R, x_d=xd, horizon=T)  # all float64: fine


def test_batch_lqt_mixed_dtypes(lq):
    A, B, Q, R, xd = lq
    with pytest.raises(TypeError, match="x0 torch.float32"):
        batch_lqt(A, B, torch.zeros(2), xd, Q, R, horizon=T)


def test_lqt_admm_nan_x0_dtype_and_shapes(lq):
    A, B, _, _, xd = lq
    Qb = torch.eye(2, dtype=f64).expand(T, 2, 2).clone()
    Rb = torch.eye(1, dtype=f64).expand(T, 1, 1).clone()
    x0 = torch.zeros(2, dtype=f64)
    with pytest.raises(ValueError, match="x0 contains NaN"):
        lqt_admm(A, B, Qb, Rb, xd, torch.tensor([math.nan, 0.0], dtype=f64), -1.0, 1.0, T)
    with pytest.raises(TypeError, match="x0 torch.float32"):
        lqt_admm(A, B, Qb, Rb, xd, x0.float(), -1.0, 1.0, T)
    with pytest.raises(ValueError, match=r"Q must have shape \(5, 2, 2\)"):
        lqt_admm(A, B, torch.eye(10, dtype=f64), Rb, xd, x0, -1.0, 1.0, T)
    with pytest.raises(ValueError, match="u_min"):
        lqt_admm(A, B, Qb, Rb, xd, x0, 1.0, -1.0, T)
    res = lqt_admm(A, B, Qb, Rb, xd + 1.0, x0, -0.5, 0.5, T)
    assert res.converged and float(res.u.abs().max()) <= 0.5 + 1e-6



# ---------------------------------------------------------------------------------------------
# issue 24: mismatched batch shapes gave torch's RuntimeError ("The size of tensor a (3) must
# match the size of tensor b (4)") without the argument's name
# ---------------------------------------------------------------------------------------------


def test_batch_lqt_mismatched_batch_shapes_name_the_argument(lq):
    A, B, Q, R, xd = lq
    A3, B3 = A.expand(3, 2, 2), B.expand(3, 2, 1)
    with pytest.raises(ValueError, match=r"x0 has batch shape \(4,\)"):
        batch_lqt(A3, B3, torch.zeros(4, 2, dtype=f64), xd, Q, R, horizon=T)
    with pytest.raises(ValueError, match=r"x_d has batch shape \(4,\)"):
        batch_lqt(A, B, torch.zeros(3, 2, dtype=f64), torch.zeros(4, T, 2, dtype=f64), Q, R, horizon=T)
    with pytest.raises(ValueError, match=r"Q has batch shape \(4,\)"):
        batch_lqt(A3, B3, torch.zeros(3, 2, dtype=f64), xd, Q.expand(4, 2 * T, 2 * T), R, horizon=T)
    res = batch_lqt(A3, B3, torch.zeros(3, 2, dtype=f64), xd, Q, R, horizon=T)  # broadcasting batches: fine
    assert res.u.shape == (3, T, 1)


def test_riccati_lqt_mismatched_batch_shapes_name_the_argument(lq):
    from anticipatory.control.lqt import riccati_lqt

    A, B, _, _, xd = lq
    Qb = torch.eye(2, dtype=f64).expand(T, 2, 2)
    Rb = torch.eye(1, dtype=f64).expand(T, 1, 1)
    with pytest.raises(ValueError, match=r"x_d has batch shape \(4,\)"):
        riccati_lqt(A.expand(3, 2, 2), B.expand(3, 2, 1), Qb, Rb, torch.zeros(4, T, 2, dtype=f64), horizon=T)
    with pytest.raises(ValueError, match=r"R has batch shape \(4,\)"):
        riccati_lqt(A.expand(3, 2, 2), B.expand(3, 2, 1), Qb, Rb.expand(4, T, 1, 1), xd, horizon=T)
    assert riccati_lqt(A.expand(3, 2, 2), B.expand(3, 2, 1), Qb, Rb, xd, horizon=T).K.shape == (3, T, 1, 2)


def test_esls_mismatched_batch_shapes_name_the_argument(lq):
    A, B, Q, R, xd = lq
    A3, B3 = A.expand(3, 2, 2), B.expand(3, 2, 1)
    with pytest.raises(ValueError, match=r"Q has batch shape \(4,\)"):
        esls(A3, B3, Q.expand(4, 2 * T, 2 * T), R, x_d=xd, horizon=T)
    with pytest.raises(ValueError, match=r"x_d has batch shape \(4,\)"):
        esls(A3, B3, Q, R, x_d=torch.zeros(4, T, 2, dtype=f64), horizon=T)
    with pytest.raises(ValueError, match=r"r has batch shape \(2,\)"):
        esls(A3, B3, Q, R, x_d=xd, r=torch.zeros(2, T, dtype=f64), horizon=T)
    assert esls(A3, B3, Q, R, x_d=xd, horizon=T).K.shape == (3, 2 * T // 2, 2 * T)
