"""Quick run of the mug-and-sugar eSLS experiment (Section 4.4.1)."""

import json

import numpy as np
import torch

from anticipatory.experiments.sls.mug_sugar import MugSugarTask, main, run_esls, total_cost


def test_sls_mug_sugar_quick(tmp_path):
    m = main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / "sls_mug_sugar.json").exists() and (tmp_path / "sls_mug_sugar.png").exists()
    saved = json.loads((tmp_path / "sls_mug_sugar.json").read_text())
    assert saved["n_init"] == 3
    # eSLS is the joint optimum of the full cost for each x0: never worse than either MPC-LQT variant
    assert m["esls_better_fraction"] == 1.0 and m["esls_better_than_strawman_fraction"] == 1.0
    assert m["cost_ratio_strawman_over_esls"] > 1.2
    assert m["cost_ratio_mpc_over_esls"] >= 1.0
    # the consistent no-memory ablation gives the same unperturbed trajectory ...
    assert m["no_memory_unperturbed_max_deviation"] < 1e-9
    # ... but the drop only follows the (pushed) mug with the memory terms
    for rec in m["memory_under_push"]:
        assert rec["drop_error_memory"] < 0.01 < rec["drop_error_no_memory"]
    assert m["memory_gain_K_t_20_absmax"] > 1.0


def test_esls_trajectory_is_the_batch_optimum_for_its_x0():
    """Independent reference: the open-loop least-squares optimum of the full stacked cost (numpy)."""
    task = MugSugarTask()
    from anticipatory.control.sls import esls, stacked_transfer_matrices

    ctrl = esls(task.A, task.B, task.Q, task.R, q=task.q, horizon=task.N)
    x0 = torch.tensor([0.3, 0.1, 0.4, 0.0, 0.0, 0.0], dtype=torch.float64)
    x, u = run_esls(task, ctrl, x0)
    Sx, Su = (M.numpy() for M in stacked_transfer_matrices(task.A, task.B, horizon=task.N))
    Q, q, R = task.Q.numpy(), task.q.numpy(), task.R.numpy()
    w = np.zeros(task.N * 6)
    w[:6] = x0.numpy()
    u_ref = np.linalg.solve(Su.T @ Q @ Su + R, Su.T @ (q - Q @ Sx @ w))
    np.testing.assert_allclose(u.reshape(-1).numpy(), u_ref, atol=1e-7)
    x_ref = (Sx @ w + Su @ u_ref).reshape(task.N, 6)
    u_ref = u_ref.reshape(task.N, 3)
    assert abs(total_cost(task, x, u) - total_cost(task, torch.tensor(x_ref), torch.tensor(u_ref))) < 1e-6
