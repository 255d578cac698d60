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

