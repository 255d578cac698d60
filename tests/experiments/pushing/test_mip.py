"""DS-MIP (anticipatory.experiments.pushing.mip): the CasADi model is the library's pusher-slider, the DS guess is
feasible."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

ca = pytest.importorskip("casadi")

from anticipatory.control.dynamics import contact_face, pusher_slider_mode, pusher_slider_xdot  # noqa: E402
from anticipatory.control.pushing import PUSHING_PARAMS, DemoGuidedPushing, PushDemo, initial_state  # noqa: E402
from anticipatory.experiments.pushing.demos import DEMO_PATH, load_demos  # noqa: E402
from anticipatory.experiments.pushing.mip import MODES, _mode_field, build_ds_mip  # noqa: E402


def _problem(H: int = 12) -> DemoGuidedPushing:
    return DemoGuidedPushing([PushDemo(d.x[: H + 1].clone(), d.u[:H].clone(), d.dt) for d in load_demos(DEMO_PATH)])


def test_mode_fields_equal_the_hybrid_model_on_its_own_mode():
    """At states of every mode the field of the (face, mode) that Table A.1 selects equals pusher_slider_xdot."""
    xs, us = ca.SX.sym("x", 7), ca.SX.sym("u", 2)
    fields = [ca.Function("g", [xs, us], [_mode_field(ca, xs, us, f, j, PUSHING_PARAMS)]) for f, j in MODES]
    demos = load_demos(DEMO_PATH)
    X = torch.cat([d.x[:-1] for d in demos])
    U = torch.cat([d.u for d in demos])
    modes = pusher_slider_mode(X, PUSHING_PARAMS)
    faces = contact_face(X[:, 3:5], PUSHING_PARAMS)
    ref = pusher_slider_xdot(X, U, PUSHING_PARAMS).numpy()
    seen = set()
    for i in range(0, X.shape[0], 7):
        m, f = int(modes[i]), int(faces[i])
        k = len(MODES) - 1 if m == 3 else MODES.index((f, m))
        seen.add(k)
        got = np.asarray(fields[k](X[i].numpy(), U[i].numpy())).reshape(-1)
        np.testing.assert_allclose(got, ref[i], atol=1e-12)
    assert len(seen) >= 3  # separation and contact modes on more than one face were exercised


def test_demonstration_is_a_feasible_initial_guess():
    prob = _problem()
    target = (prob.keys[0] + torch.tensor([0.01, 0.01, math.radians(3)], dtype=torch.float64)).numpy()
    mip = build_ds_mip(prob, target, 0, initial_state(params=prob.params).numpy())
    g = ca.Function("g", [mip["nlp"]["x"]], [mip["nlp"]["g"]])(mip["x0"]).full().reshape(-1)
    assert np.all(g >= mip["lbg"] - 1e-9) and np.all(g <= mip["ubg"] + 1e-9)
    assert np.all(mip["x0"] >= mip["lbx"]) and np.all(mip["x0"] <= mip["ubx"])
    n_bin = sum(mip["discrete"])
    assert n_bin == prob.T * (len(MODES) + 4)
    # the cost at the guess equals DS-DDP's cost (6.6) of the demonstration's controls and states
    f = float(ca.Function("f", [mip["nlp"]["x"]], [mip["nlp"]["f"]])(mip["x0"]))
    z = prob.augment(initial_state(params=prob.params), torch.as_tensor(target)[None], torch.tensor([0]))
    zT = torch.cat([prob.X[0, -1], z[0, 7:]])
    run = prob.cost_ds(None, prob.U[0], None).sum()
    assert f == pytest.approx(float(run + prob.terminal(zT)), rel=1e-10)


@pytest.mark.slow
def test_quick_run(tmp_path):
    from anticipatory.experiments.pushing.mip import main

    m = main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / "push_mip.png").stat().st_size > 0
    assert m["binaries_per_target"] == 4 * (len(MODES) + 4)
