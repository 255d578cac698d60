"""BGMM defaults on a small real-like dataset (issue 14, item 12).

LASA is not available offline (movement_primitives downloads it), so the data are 7 demonstrations of
the committed pouring database (data/pouring_1d.npz: tilt trajectories of the scripted, noisy
demonstrator, 60 samples each), in time-driven GMR (phase -> tilt) with K = 10 as in the report.
Reference: the spread of the demonstrations, computed with numpy.
"""

from pathlib import Path

import numpy as np
import pytest
import torch

from anticipatory.lfd.bgmm import BayesianGMM
from anticipatory.lfd.promp import ProMP

DATA = Path(__file__).resolve().parents[2] / "data" / "pouring_1d.npz"


def _subset():
    with np.load(DATA) as z:
        Y = z["trajectories"][::14][:7]  # (7, 60, 1) rad, contexts spread over the pitcher fill
    t = np.linspace(0.0, 1.0, Y.shape[1])
    X = np.concatenate([np.repeat(t[None], Y.shape[0], 0)[..., None], Y], -1).reshape(-1, 2)  # (N*T, 2)
    return Y, t, X


def _median_sigma(bg, t):
    ale, epi = bg.decompose(torch.tensor(t[:, None]), [0])
    var = ale.cov[..., 0, 0] + epi.cov[..., 0, 0]  # total = aleatoric + epistemic (Eqs. 7.12-7.14)
    return float(np.median(np.sqrt(var.numpy())))


def test_time_driven_gmr_uncertainty_has_the_scale_of_the_demonstrations():
    Y, t, X = _subset()
    spread = float(np.median(Y[..., 0].std(0, ddof=1)))  # numpy reference, rad
    fitted = BayesianGMM(10, random_state=0).fit(torch.tensor(X), n_demos=7)  # the default (min_count=1)
    assert bool((fitted.nu - 2 >= 1 - 1e-9).all())  # no prior-only component left (nu_0 = D = 2)
    sigma = _median_sigma(fitted, t)
    assert 0.3 * spread < sigma < 3.0 * spread, (sigma, spread)
    # min_count=0 keeps scikit-learn's posterior with its prior-only components: the reported failure.
    legacy = BayesianGMM(10, random_state=0, min_count=0).fit(torch.tensor(X), n_demos=7)
    assert legacy.n_fitted_components == 10 and _median_sigma(legacy, t) > 10 * spread
    long = BayesianGMM(10, random_state=0, max_iter=300, min_count=1).fit(torch.tensor(X), n_demos=7)
    assert _median_sigma(long, t) < 3.0 * spread


def test_min_count_validation_and_no_op_when_every_component_is_supported():
    _, _, X = _subset()
    a = BayesianGMM(3, random_state=0, min_count=0).fit(torch.tensor(X), n_demos=7)
    b = BayesianGMM(3, random_state=0, min_count=1).fit(torch.tensor(X), n_demos=7)
    if bool((a.nu - 2 >= 1).all()):
        for k in ("m", "W", "nu", "log_weights"):
            torch.testing.assert_close(getattr(a, k), getattr(b, k))
    with pytest.raises(ValueError, match="min_count"):
        BayesianGMM(3, min_count=-1)


def test_promp_bgmm_on_seven_demonstrations_with_defaults():
    Y, _, _ = _subset()
    promp = ProMP(1, 20).fit(torch.tensor(Y), weight_model="bgmm")
    traj = promp.mean_trajectory(60)
    assert torch.isfinite(traj).all()
    np.testing.assert_allclose(traj.reshape(-1).numpy(), Y[..., 0].mean(0), atol=0.3)
