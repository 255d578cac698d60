"""Issue 24, item 3 (library inputs): ProMP.condition_on_viapoint with mismatched batch shapes and
BayesianGMM.fit on bad data/priors raise ValueError/TypeError naming the argument; an unconverged
BGMM fit warns."""

import warnings

import numpy as np
import pytest
import torch

from anticipatory.lfd.bgmm import BayesianGMM
from anticipatory.lfd.promp import ProMP


def _batched():
    g = torch.Generator().manual_seed(0)
    Y = torch.randn(6, 30, 2, dtype=torch.float64, generator=g).cumsum(1)
    S = torch.rand(6, 1, dtype=torch.float64, generator=g)
    return ProMP(2, 5).fit(Y, contexts=S).condition_on_context(torch.rand(3, 1, dtype=torch.float64, generator=g))


@pytest.mark.parametrize("case, name", [
    (dict(t=0.5, y=torch.zeros(2, 2)), "y"),
    (dict(t=torch.tensor([0.1, 0.5]), y=torch.zeros(3, 2)), "t"),
    (dict(t=0.5, y=torch.zeros(3, 2), cov=torch.eye(2).expand(2, 2, 2)), "cov"),
    (dict(t=0.5, y=torch.zeros(3, 2), cov=torch.ones(2)), "cov"),
])
def test_condition_on_viapoint_names_the_mismatched_batch(case, name):
    """Before: torch's RuntimeError "The size of tensor a (2) must match ..." without an argument name."""
    pb = _batched()
    kw = {k: v.double() if torch.is_tensor(v) else v for k, v in case.items()}
    with pytest.raises(ValueError, match=rf"^{name}(\b| and).*batch shapes must broadcast"):
        pb.condition_on_viapoint(kw.pop("t"), kw.pop("y"), **kw)


def test_condition_on_viapoint_broadcasting_batches_still_work():
    pb = _batched()
    a = pb.condition_on_viapoint(torch.tensor([0.1, 0.5, 0.7], dtype=torch.float64), torch.zeros(3, 2,
                                 dtype=torch.float64))  # fmt: skip
    b = pb.condition_on_viapoint(0.5, torch.zeros(2, dtype=torch.float64))
    assert a.batch_shape == b.batch_shape == (3,)
    # batched == per-sample loop
    ys = torch.randn(3, 2, dtype=torch.float64)
    one = pb.condition_on_viapoint(0.4, ys, cov=1e-4)
    for i in range(3):
        single = ProMP(2, 5)._with_state(pb.log_weights[i], pb.means[i], pb.covs[i], None, 0)
        ref = single.condition_on_viapoint(0.4, ys[i], cov=1e-4)
        torch.testing.assert_close(one.means[i], ref.means)


@pytest.mark.parametrize("X, prior, exc, name", [
    (np.zeros((0, 3)), {}, ValueError, "X"),
    (np.zeros((1, 3)), {}, ValueError, "X"),
    (np.array([["a", "b"], ["c", "d"], ["e", "f"]]), {}, TypeError, "X"),
    (None, {"weight_concentration_prior": float("nan")}, ValueError, "weight_concentration_prior"),
    (None, {"mean_precision_prior": float("nan")}, ValueError, "mean_precision_prior"),
    (None, {"degrees_of_freedom_prior": float("inf")}, ValueError, "degrees_of_freedom_prior"),
    (None, {"degrees_of_freedom_prior": "3"}, TypeError, "degrees_of_freedom_prior"),
    (None, {"mean_prior": [float("nan"), 0.0]}, ValueError, "mean_prior"),
    (None, {"covariance_prior": [1.0, float("nan")]}, ValueError, "covariance_prior"),
    ("huge", {}, ValueError, "X"),
])
def test_bgmm_fit_names_the_bad_argument(X, prior, exc, name):
    """Before: empty data blamed n_demos; strings / NaN priors / 1e200 data gave scikit-learn's
    messages without the argument."""
    rng = np.random.default_rng(0)
    if X is None:
        X = rng.normal(size=(10, 2))
    elif isinstance(X, str):
        X = rng.normal(size=(10, 2)) * 1e200
    with pytest.raises(exc, match=rf"^{name}\b"):
        BayesianGMM(2, random_state=0, **prior).fit(X)


def test_bgmm_fit_stopping_at_max_iter_warns_naming_the_fit():
    """Before: time-driven GMR fits stopped at max_iter unconverged (3 of 4 LASA fits) silently."""
    from sklearn.exceptions import ConvergenceWarning

    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, 60)
    X = np.concatenate([np.tile(t, 7)[:, None], (np.sin(3 * t)[None] + 0.05 * rng.normal(size=(7, 60))).reshape(-1, 1)],
                       1)  # fmt: skip
    with pytest.warns(ConvergenceWarning, match=r"BayesianGMM\.fit .*max_iter=2"):
        bg = BayesianGMM(5, random_state=0, max_iter=2).fit(X, n_demos=7)
    assert not bg.fit_info.converged
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        bg = BayesianGMM(2, random_state=0, max_iter=500).fit(X, n_demos=7)
    assert bg.fit_info.converged
