"""benchmarks.bench_push_fddp: the Crocoddyl action models equal the library's pushing OCP."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from anticipatory.control.pushing import DemoGuidedPushing, initial_state
from anticipatory.experiments.pushing.demos import DEMO_PATH, load_demos

# benchmarks/ is a folder of scripts, not an installed package: load the file itself
_spec = importlib.util.spec_from_file_location(
    "bench_push_fddp", Path(__file__).resolve().parents[2] / "benchmarks" / "bench_push_fddp.py"
)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


@pytest.fixture(scope="module")
def prob():
    return DemoGuidedPushing(load_demos(DEMO_PATH))


def _points(prob, j, n=12, seed=0):
    g = np.random.default_rng(seed)
    ts = g.integers(0, prob.T, n)
    x = prob.X[j, ts].numpy() + 0.01 * g.standard_normal((n, 7))
    u = prob.U[j, ts].numpy() + 0.6 * g.standard_normal((n, 2))  # some |u| beyond u_l
    return ts, x, u


@pytest.mark.parametrize("dc", [False, True], ids=["ds", "dc"])
def test_running_cost_kernel_equals_the_library_costs(prob, dc):
    j = 1
    ts, x, u = _points(prob, j)
    target = torch.tensor([0.1, -0.05, 0.4], dtype=torch.float64)
    z = prob.augment(initial_state(), target.expand(len(ts), 3), torch.full((len(ts),), j))
    z[:, :7] = torch.from_numpy(x)
    uu, tt = torch.from_numpy(u), torch.from_numpy(ts)
    cost = prob.running_dc if dc else prob.running_ds
    ref = cost(z, uu, tt).numpy()
    lx_r, lu_r, lxx_r, _, luu_r = cost.derivatives(z, uu, tt)
    cfg = prob.config
    for i, t in enumerate(ts):
        d = (np.empty(7), np.empty(2), np.empty(7), np.empty(2))
        c = bench._running_cost(x[i], u[i], prob.X[j, t].numpy(), prob.W_sw[j, t].numpy(), prob.U[j, t].numpy(),
                                prob.u_l.numpy(), cfg.R, cfg.K, cfg.R_dv, cfg.R_du, dc, True, *d)  # fmt: skip
        assert c == pytest.approx(ref[i], rel=1e-12)
        np.testing.assert_allclose(d[0], lx_r[i, :7].numpy(), rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(d[1], lu_r[i].numpy(), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(d[2], torch.diagonal(lxx_r[i])[:7].numpy(), rtol=1e-12)
        np.testing.assert_allclose(d[3], torch.diagonal(luu_r[i]).numpy(), rtol=1e-12)


@pytest.mark.parametrize("dc", [False, True], ids=["ds", "dc"])
def test_action_models_equal_the_library_problem(prob, dc):
    pytest.importorskip("crocoddyl")
    j = 2
    target = np.array([0.12, -0.1, 1.0])
    running, terminal = bench.make_models(prob, target, j, dc)
    ts, x, u = _points(prob, j, n=8, seed=1)
    z = prob.augment(initial_state(), torch.from_numpy(target).expand(len(ts), 3), torch.full((len(ts),), j))
    z[:, :7] = torch.from_numpy(x)
    uu, tt = torch.from_numpy(u), torch.from_numpy(ts)
    nxt = prob.dynamics(z, uu)[:, :7].numpy()
    A, B = prob.jacobians(z, uu)
    cost = (prob.running_dc if dc else prob.running_ds)(z, uu, tt).numpy()
    for i, t in enumerate(ts):
        m = running[t]
        data = m.createData()
        m.calc(data, x[i], u[i])
        m.calcDiff(data, x[i], u[i])
        np.testing.assert_allclose(data.xnext, nxt[i], rtol=1e-13, atol=1e-15)
        assert data.cost == pytest.approx(cost[i], rel=1e-12)
        np.testing.assert_allclose(data.Fx, A[i, :7, :7].numpy(), atol=1e-12)
        np.testing.assert_allclose(data.Fu, B[i, :7].numpy(), atol=1e-12)
    data = terminal.createData()
    terminal.calc(data, x[0])
    terminal.calcDiff(data, x[0])
    assert data.cost == pytest.approx(float(prob.terminal(z[0])), rel=1e-12)
    vx, Vxx = prob.terminal_cost.derivatives(z[0])
    np.testing.assert_allclose(data.Lx, vx[:7].numpy(), rtol=1e-12)
    np.testing.assert_allclose(data.Lxx, Vxx[:7, :7].numpy(), rtol=1e-12)


@pytest.mark.parametrize("argv", [["--methods", "ws"], ["--methods", "xx"], ["--targets", "0"]])
def test_cli_rejects_bad_arguments(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        bench.main(argv)
    assert exc.value.code == 2 and "error:" in capsys.readouterr().err
