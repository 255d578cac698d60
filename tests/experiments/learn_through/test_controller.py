"""anticipatory.experiments.learn_through.controller: the loss's gradient through the controllers, CMA-ES, --quick."""

import json
import math

import numpy as np
import pytest
import torch

from anticipatory.experiments.learn_through import controller as ltc


@pytest.fixture(scope="module")
def setup():
    return ltc.make_setup(n_demos=12, n_steps=11, seed=1)


def test_reference_is_the_promp_mean_and_demos_violate_the_requirement(setup):
    # θ₀ is the fitted mean: the reference equals ProMP.mean_trajectory (independently tested code).
    ref = setup.reference(setup.theta0)
    assert torch.allclose(ref, setup.promp.mean_trajectory(setup.T), atol=1e-12)
    # The requirement is new: every demonstration misses the via-point by > 5 cm and leaves the half-space.
    for d in setup.demos:
        task, parts = setup.task(d)
        assert math.sqrt(float(parts["via_cm2"])) > 5.0 and float(parts["box_cm2"]) > 0.0
    # KL closed form: ½ dᵀ Σ₀⁻¹ d against numpy.
    d = np.random.default_rng(0).normal(size=setup.theta0.numel()) * 1e-3
    ref_kl = 0.5 * d @ np.linalg.solve(setup.cov0.numpy(), d)
    assert math.isclose(float(setup.kl(setup.theta0 + torch.as_tensor(d))), ref_kl, rel_tol=1e-8)


@pytest.mark.parametrize("name", ["lqt", "esls"])
def test_loss_gradient_through_linear_controllers_matches_finite_differences(setup, name):
    run = ltc.controller_path(setup, name)

    def loss(th):
        return setup.task(run(th))[0] + setup.kl(th)

    th = (setup.theta0 + 0.01).clone().requires_grad_(True)
    loss(th).backward()
    g = th.grad
    rng = np.random.default_rng(2)
    for _ in range(3):
        v = torch.as_tensor(rng.normal(size=th.numel()))
        eps = 1e-6
        with torch.no_grad():
            fd = (loss(th + eps * v) - loss(th - eps * v)) / (2 * eps)
        assert math.isclose(float(g @ v), float(fd), rel_tol=1e-6, abs_tol=1e-6)


@pytest.mark.slow  # ~6 iLQR solves of the 7-DOF arm
def test_loss_gradient_through_joint_ilqr_matches_finite_differences(setup):
    solver = ltc._JointILQR(setup)
    solver.tol = 1e-12  # converge tightly: the implicit gradient assumes a stationary point
    run = ltc.controller_path(setup, "ilqr", solver)
    th = setup.theta0.clone().requires_grad_(True)
    out = setup.task(run(th))[0]
    out.backward()
    g = th.grad
    v = torch.as_tensor(np.random.default_rng(3).normal(size=th.numel()))
    eps = 1e-4
    with torch.no_grad():
        fd = (setup.task(run(th + eps * v))[0] - setup.task(run(th - eps * v))[0]) / (2 * eps)
    assert math.isclose(float(g @ v), float(fd), rel_tol=1e-3)


def test_cma_es_finds_the_minimum_of_an_ill_conditioned_quadratic():
    rng = np.random.default_rng(0)
    Q = np.diag(np.logspace(0, 3, 6))
    x_star = rng.normal(size=6)
    hist, best = ltc.cma_es(lambda x: float((x - x_star) @ Q @ (x - x_star)), np.zeros(6), 0.5, 3000, seed=0)
    assert len(hist) <= 3000 and hist[0] == pytest.approx(float(x_star @ Q @ x_star))
    np.testing.assert_allclose(best, x_star, atol=1e-3)


def test_evals_to_target():
    assert ltc._evals_to([5.0, 4.0, 6.0, 2.0], 3.0) == 4
    assert ltc._evals_to([5.0, 4.0], 3.0) is None


def test_quick_run_lqt(tmp_path):
    res = ltc.main(["--quick", "--controllers", "lqt", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "learn_through_controller.json").read_text())
    assert (tmp_path / "learn_through_controller.png").exists() and data["quick"] is True
    r = res["rows"]["lqt"]
    assert r["loss_after_gradient"] < 0.5 * r["loss_before"]
    assert r["via_miss_cm_after"] < r["via_miss_cm_before"]
    # The PyBullet Panda executes the plan: its measured task loss is close to the model's.
    assert abs(r["pybullet_task_after"] - r["task_after"]) < 0.25 * r["task_after"] + 1.0
    for meth in ("tpe", "cma_es"):
        assert data["curves"]["lqt"][meth][0] == pytest.approx(r["loss_before"])  # θ₀ evaluated first
