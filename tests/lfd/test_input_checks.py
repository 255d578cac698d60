"""Clear errors instead of silent NaN or raw torch RuntimeErrors (issue 14, item 7)."""

import pytest
import torch

from anticipatory.control.lqt import batch_lqt
from anticipatory.lfd.distributions import Gaussian
from anticipatory.lfd.promp import ProMP

f64 = torch.float64


def test_promp_load_state_dict_rejects_nan_buffers():
    y = torch.linspace(0, 1, 20, dtype=f64)
    demos = torch.stack([torch.sin(3 * y + 0.1 * i) for i in range(5)])[..., None]  # (5, 20, 1)
    sd = ProMP(1, 6).fit(demos).state_dict()
    ProMP(1, 6).load_state_dict(sd)  # fine as saved
    for key in ("means", "covs"):
        bad = {k: v.clone() if torch.is_tensor(v) else v for k, v in sd.items()}
        bad[key].view(-1)[0] = float("nan")
        with pytest.raises(ValueError, match=f"state_dict\\['{key}'\\] contains NaN"):
            ProMP(1, 6).load_state_dict(bad)


def test_gaussian_dtype_and_batch_mismatches_are_named():
    g = Gaussian(torch.zeros(3, 2, dtype=f64), torch.eye(2, dtype=f64).expand(3, 2, 2))
    with pytest.raises(TypeError, match="dtype"):
        g.log_prob(torch.zeros(2, dtype=torch.float32))
    with pytest.raises(ValueError, match="does not broadcast"):
        g.log_prob(torch.zeros(4, 2, dtype=f64))
    other32 = Gaussian(torch.zeros(3, 2), torch.eye(2).expand(3, 2, 2))
    with pytest.raises(TypeError, match="dtype"):
        g.product(other32)
    with pytest.raises(ValueError, match="does not broadcast"):
        g.product(Gaussian(torch.zeros(4, 2, dtype=f64), torch.eye(2, dtype=f64).expand(4, 2, 2)))
    assert g.log_prob(torch.zeros(5, 3, 2, dtype=f64)).shape == (5, 3)  # broadcasting still works


def test_batch_lqt_dtype_mix_is_a_type_error():
    A, B = torch.eye(2, dtype=f64), torch.ones(2, 1, dtype=f64)
    args = dict(x_d=torch.zeros(3, 2, dtype=f64), Q=torch.eye(6, dtype=f64), R=torch.eye(3, dtype=f64), horizon=3)
    with pytest.raises(TypeError, match="x0 torch.float32"):
        batch_lqt(A, B, torch.zeros(2), **args)
    assert batch_lqt(A, B, torch.zeros(2, dtype=f64), **args).u.shape == (3, 1)


def test_gaussian_batch_mismatch_names_both_arguments():
    from anticipatory.lfd.distributions import Gaussian

    with pytest.raises(ValueError, match=r"mean batch shape \(2,\) and cov batch shape \(4,\)"):
        Gaussian(torch.zeros(2, 3, dtype=torch.float64), torch.eye(3, dtype=torch.float64).expand(4, 3, 3))
