"""The pouring variant of learning through controllers (anticipatory.experiments.pouring.learn_through)."""

from __future__ import annotations

import json

import pytest
import torch

from anticipatory.experiments.pouring.learn_through import PouringSetup, main


@pytest.fixture(scope="module")
def setup():
    return PouringSetup(fill=0.3, n_demos=2, n_basis=5, offset=(-0.04, 0.03), kl_weight=1e-3, sweeps=1)


def test_surrogate_gradient_matches_finite_differences(setup):
    g = torch.Generator().manual_seed(0)
    v = torch.randn(setup.theta0.shape, generator=g, dtype=torch.float64)
    theta = setup.theta0.clone().requires_grad_(True)
    setup.loss(theta).backward()
    h = 1e-6
    with torch.no_grad():
        fd = (setup.loss(setup.theta0 + h * v) - setup.loss(setup.theta0 - h * v)) / (2 * h)
    assert float(theta.grad @ v) == pytest.approx(float(fd), rel=1e-5)


def test_moved_robot_shifts_the_predicted_pitcher_by_the_offset(setup):
    """Same joints, base moved by (dx, dy): every predicted pitcher position moves by exactly that."""
    with torch.no_grad():
        p_moved, R_moved = setup.predicted_pitcher(setup.theta0)
        p_taught, R_taught = setup.predicted_pitcher(setup.theta0, setup.taught)
    shift = torch.tensor([-0.04, 0.03, 0.0], dtype=torch.float64).expand_as(p_moved)
    torch.testing.assert_close(p_moved - p_taught, shift)
    torch.testing.assert_close(R_moved, R_taught)


@pytest.mark.slow
def test_quick_run_writes_results(tmp_path):
    m = main(["--quick", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "learn_through_pouring.json").read_text())
    assert (tmp_path / "learn_through_pouring.png").stat().st_size > 0
    assert data["checks"][-1]["surrogate"] < data["checks"][0]["surrogate"]
    assert m["steps"] == 8
