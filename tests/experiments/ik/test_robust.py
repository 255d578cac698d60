"""anticipatory.experiments.ik.robust --quick: the chance constraint holds for ≈ η of the sampled lines."""

import json

import numpy as np

from anticipatory.experiments.ik import robust as exp


def test_quick_run(tmp_path):
    exp.main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / f"{exp.NAME}.json").exists() and (tmp_path / f"{exp.NAME}.png").exists()
    data = json.loads((tmp_path / f"{exp.NAME}.json").read_text())
    etas = np.asarray(data["etas"])
    # the optimum sits on the cone boundary: exact probability = η (closed form of A.2.5)
    np.testing.assert_allclose(data["exact_probability_mean"], etas, atol=1e-4)
    # 1000 sampled lines: binomial standard error ≤ 0.016, averaged over starts
    np.testing.assert_allclose(data["satisfaction"]["mean"], etas, atol=0.04)
    assert abs(data["eta_0.8"]["satisfaction_mean"] - 0.8) <= 0.04
    assert data["converged_fraction"] == 1.0
