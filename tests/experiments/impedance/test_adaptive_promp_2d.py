"""adaptive_promp_2d (Figs. 6.6-6.8) in --quick mode, plus its simulator against a closed form."""

import json
import math

import numpy as np
import torch

from anticipatory.experiments.impedance import adaptive_promp_2d as exp


class ConstantForce:
    """A fake controller returning a constant action (for the simulator check)."""

    def __init__(self, u):
        self.u = u

    def __call__(self, q, dq, t, s=None):
        class Out:
            pass

        o = Out()
        o.u, o.q_ref, o.mode = self.u.expand_as(q), q, torch.zeros(q.shape[:-1], dtype=torch.long)
        return o


def test_simulate_exact_zero_order_hold():
    u = torch.tensor([1.0, -2.0], dtype=torch.float64)
    q0 = torch.tensor([0.1, 0.2], dtype=torch.float64)
    dq0 = torch.tensor([0.5, 0.0], dtype=torch.float64)
    r = exp.simulate(ConstantForce(u), q0, dq0, duration=0.5, dt=0.01, mass=2.0)
    t = r["t"][:, None]
    ref = q0.numpy() + dq0.numpy() * t + 0.5 * (u.numpy() / 2.0) * t**2
    np.testing.assert_allclose(r["q"], ref, atol=1e-12)


def test_demos_shapes():
    rng = np.random.default_rng(0)
    assert exp.drawing_demos(5, 50, rng).shape == (5, 50, 2)
    d, lab = exp.obstacle_demos(6, 40, rng)
    assert d.shape == (6, 40, 2) and lab.tolist() == [0, 0, 0, 1, 1, 1]
    # the two modes pass on opposite sides of the obstacle centre (0.5, 0)
    mid = d[:, 20, 1]
    assert (mid[:3] < -0.15).all() and (mid[3:] > 0.15).all()
    d, s = exp.target_demos(4, 30, rng)
    np.testing.assert_allclose(d[:, -1], s, atol=1e-12)  # each demo ends at its target context


def test_quick_run(tmp_path):
    m = exp.main(["--quick", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "adaptive_promp_2d.json").read_text())
    assert (tmp_path / "adaptive_promp_2d.png").stat().st_size > 0
    assert set(data) >= {"drawing", "obstacle", "target", "claims"}
    for name in ("proposed", "original", "stiff"):
        for key in ("tracking_rms", "tracking_rms_unperturbed", "deviation_from_unperturbed_rms"):
            v = data["drawing"]["perturbed"][name][key]
            assert math.isfinite(v) and v >= 0
        assert math.isfinite(data["obstacle"][name]["pushed"]["tracking_rms"])
        assert len(data["target"][name]["final_target_error"]) == 3
    assert all(isinstance(v, bool) for v in data["claims"].values())
    # the qualitative results that hold already at the quick 100 Hz rate
    assert m["claims"]["perturbed_proposed_better_than_original"]
    assert m["claims"]["all_switch_mode_after_push"]
    assert m["claims"]["target_proposed_reaches_new_target"]
