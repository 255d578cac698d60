"""anticipatory.experiments.ik.humanoid: split-joint kinematics vs MuJoCo, and the --quick run."""

import json

import numpy as np
import pytest
import torch

from anticipatory.experiments.ik import humanoid as exp


@pytest.fixture(scope="module")
def hum():
    return exp.Humanoid()


def test_kinematics_and_com_match_mujoco(hum):
    import mujoco

    assert hum.dof >= 20
    q = hum.lower + (hum.upper - hum.lower) * torch.rand(3, hum.dof, generator=torch.Generator().manual_seed(0),
                                                          dtype=torch.float64)  # fmt: skip
    frames = hum.frames(q)
    com = hum.features(q)[0]
    data = mujoco.MjData(hum.model)
    for b in range(3):
        data.qpos[:] = 0.0
        data.qpos[hum.qpos_index] = q[b].numpy()
        mujoco.mj_kinematics(hum.model, data)
        mujoco.mj_comPos(hum.model, data)
        for name, _, _ in hum.bodies:
            i = mujoco.mj_name2id(hum.model, mujoco.mjtObj.mjOBJ_BODY, name)
            np.testing.assert_allclose(frames[name][b, :3, 3].numpy(), data.xpos[i], atol=1e-6)
        np.testing.assert_allclose(com[b].numpy(), data.subtree_com[1], atol=1e-6)  # torso subtree = all
        i = mujoco.mj_name2id(hum.model, mujoco.mjtObj.mjOBJ_BODY, hum.hand_body)  # the split model's
        hand = data.xpos[i] + data.xmat[i].reshape(3, 3) @ hum.hand_offset.numpy()
        np.testing.assert_allclose(hum.features(q)[1][b].numpy(), hand, atol=1e-6)
        feet = hum.features(q)[2][b].numpy()
        for k, name in enumerate(hum.foot_bodies):  # the bodies that carry the feet's geoms
            i = mujoco.mj_name2id(hum.model, mujoco.mjtObj.mjOBJ_BODY, name)
            np.testing.assert_allclose(feet[12 * k:12 * k + 3], data.xpos[i], atol=1e-6)
            np.testing.assert_allclose(feet[12 * k + 3:12 * k + 12], data.xmat[i], atol=1e-6)


def test_split_keeps_single_joint_bodies():
    xml = "<mujoco><worldbody><body name='a'><joint name='j' type='hinge' pos='0 0 0.1'/>" \
          "<joint name='k' type='hinge'/><geom type='sphere' size='0.1'/></body></worldbody></mujoco>"  # fmt: skip
    out, mapping = exp.split_composite_joints(xml)
    assert mapping["a"] == "a__k" and "a__j__back" in out


def test_quick_run(tmp_path):
    exp.main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / f"{exp.NAME}.json").exists() and (tmp_path / f"{exp.NAME}.png").exists()
    data = json.loads((tmp_path / f"{exp.NAME}.json").read_text())
    assert data["dof"] >= 20
    for mode in ("proj", "h"):
        s = data["summary"][mode]
        assert s["n_f"]["mean"] >= s["n_j"]["mean"] / 2 > 0
        assert 0.0 <= s["success_rate"] <= 1.0


def test_solve_chunks_resumes_and_rejects_other_starts(hum, tmp_path):
    import pytest

    task = exp.make_task(hum)
    q0 = hum.lower + (hum.upper - hum.lower) * torch.rand(3, hum.dof, generator=torch.Generator().manual_seed(1),
                                                          dtype=torch.float64)  # fmt: skip
    opts = dict(exp.OPTS, max_outer=1, max_inner=3)
    part, done = exp.solve_chunks(hum, q0, task, opts, 2, tmp_path, max_chunks=1)  # 1 of the 2 chunks
    assert done == 2 and sorted(p.name for p in tmp_path.iterdir()) == ["chunk_0000.json"]
    full, done = exp.solve_chunks(hum, q0, task, opts, 2, tmp_path)  # resumes: solves chunk 1 only
    assert done == 3 and len(full["proj"]["n_f"]) == 3 and full["proj"]["n_f"][:2] == part["proj"]["n_f"]
    alone = exp.solve(hum, q0[2:], "h", task, **opts)["res"]  # the last chunk is that start alone
    assert full["h"]["n_f"][2] == int(alone.n_f[0])
    with pytest.raises(ValueError, match="other starts"):
        exp.solve_chunks(hum, q0.flip(0), task, opts, 2, tmp_path)


def test_workers_share_a_resume_folder_through_claims(hum, tmp_path):
    from filelock import FileLock

    task = exp.make_task(hum)
    q0 = hum.lower + (hum.upper - hum.lower) * torch.rand(4, hum.dof, generator=torch.Generator().manual_seed(2),
                                                          dtype=torch.float64)  # fmt: skip
    opts = dict(exp.OPTS, max_outer=1, max_inner=3)
    claim = tmp_path / "chunk_0000.claim"
    held = FileLock(str(claim), timeout=0)
    held.acquire()  # another worker is solving chunk 0
    part, done = exp.solve_chunks(hum, q0, task, opts, 2, tmp_path)
    assert done == 0 and (tmp_path / "chunk_0001.json").exists() and not (tmp_path / "chunk_0000.json").exists()
    assert not (tmp_path / "chunk_0001.claim").exists()
    held.release()  # that worker died: its claim file is left, unlocked, and taken over
    assert claim.exists()
    full, done = exp.solve_chunks(hum, q0, task, opts, 2, tmp_path)
    assert done == 4 and not claim.exists() and (tmp_path / "chunk_0000.json").exists()
    data = json.loads((tmp_path / "chunk_0000.json").read_text())
    data["key"].pop("kinematics")  # a chunk of the earlier (chain) kinematics path does not mix
    (tmp_path / "chunk_0000.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="kinematics"):
        exp.solve_chunks(hum, q0, task, opts, 2, tmp_path)


def test_feature_map_equals_the_formula(hum):
    q = hum.lower + (hum.upper - hum.lower) * torch.rand(4, hum.dof, generator=torch.Generator().manual_seed(3),
                                                         dtype=torch.float64)  # fmt: skip
    fast = hum.features(q)
    T = hum.chain.forward_kinematics_tensor(q, analytical_grad=False)
    for a, b in zip(fast, hum.features_of_transforms(T)):
        torch.testing.assert_close(a, b, atol=1e-13, rtol=0)
