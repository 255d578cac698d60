"""anticipatory.experiments.alspg.push_mpc --quick: files written, metrics present and sane."""

import json
import math

import pytest

from anticipatory.experiments.alspg import push_mpc as push_mpc


def test_quick_run(tmp_path):
    res = push_mpc.main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / "push_mpc.json").exists() and (tmp_path / "push_mpc.png").exists()
    data = json.loads((tmp_path / "push_mpc.json").read_text())
    for solver in ("ilqr", "alspg"):
        for part in ("planning_summary", "mpc_summary"):
            s = data[part][solver]
            assert s["time_s"]["mean"] > 0 and s["n_f"]["mean"] >= 1 and s["n_j"]["mean"] >= 1
            assert s["n_f_steps"]["mean"] == pytest.approx(
                s["n_f"]["mean"]
                * (data["config"]["plan_horizon"] if part == "planning_summary" else data["config"]["mpc_horizon"])
            )
        for r in res["planning"][solver]:
            h = r["cost_history"]
            assert all(math.isfinite(v) for v in h)
            assert h[-1] <= h[0] + 1e-12  # both solvers decrease the cost from the shared start
            assert len(r["path"]) == data["config"]["plan_horizon"] + 1
    assert data["config"]["goals"][0] == pytest.approx([0.1, 0.1, math.pi / 3])
    assert data["mpc_time_ratio_ilqr_over_alspg"] > 0


def test_task_rejects_bad_goal():
    with pytest.raises(ValueError, match="goal must have shape"):
        push_mpc.PushTask([0.1, 0.1])


def test_ilqr_cost_derivatives_match_autodiff():
    """The exact derivatives iLQR is given equal autodiff of the task's own costs."""
    import torch

    from anticipatory.experiments.alspg.push_mpc import PushTask, _Running, _Terminal

    task = PushTask(torch.tensor([0.1, -0.05, 0.7], dtype=torch.float64))
    g = torch.Generator().manual_seed(0)
    x = torch.randn(5, 7, generator=g, dtype=torch.float64)
    u = torch.randn(5, 2, generator=g, dtype=torch.float64)
    t = torch.zeros(5, dtype=torch.long)
    vx, Vxx = _Terminal(task).derivatives(x)
    lx, lu, lxx, lux, luu = _Running(task).derivatives(x, u, t)
    for i in range(5):
        torch.testing.assert_close(vx[i], torch.func.grad(task.terminal)(x[i]), rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(Vxx[i], torch.func.hessian(task.terminal)(x[i]), rtol=1e-12, atol=1e-12)

        def f(zz, i=i):
            return task.running(zz[:7], zz[7:], t[i])

        z = torch.cat([x[i], u[i]])
        gz, Hz = torch.func.grad(f)(z), torch.func.hessian(f)(z)
        torch.testing.assert_close(torch.cat([lx[i], lu[i]]), gz, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(lxx[i], Hz[:7, :7], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(lux[i], Hz[7:, :7], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(luu[i], Hz[7:, 7:], rtol=1e-12, atol=1e-12)
