"""The controlled-experiment module of issue 23 on a tiny proxy study."""

import json

import numpy as np

from anticipatory.experiments.pouring.ablation import main, teacher_noise
from anticipatory.experiments.pouring.active import main as study
from anticipatory.lfd.context_active import held_out_error
from anticipatory.lfd.context_models import BGMMContextModel


def test_teacher_noise_against_brute_force():
    rng = np.random.default_rng(0)
    C = rng.uniform(0, 1, (7, 2))
    Y = rng.normal(0, 0.1, (7, 5, 1))
    ref = []
    for i in range(7):
        j = min((k for k in range(7) if k != i), key=lambda k: np.abs(C[i] - C[k]).sum())
        ref.append(np.sqrt(np.mean((Y[i] - Y[j]) ** 2)))
    assert teacher_noise(C, Y) == np.degrees(np.mean(ref))


def test_ablation_on_a_small_proxy_study(tmp_path):
    ck = tmp_path / "ck"
    study(["--dims", "1", "--proxy", "--quick", "--out", str(tmp_path), "--checkpoint", str(ck),
           "--strategies", "ours", "random"])
    rec = main(["--dims", "1", "--checkpoint", str(ck), "--seeds", "2", "--counts", "0", "3",
                "--variants", "capN", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "pouring_ablation_1d.json").read_text())
    assert set(saved["proxy"]) == {"ours", "random"} and set(saved["proxy"]["ours"]) == {"mode", "mean", "capN"}
    assert (tmp_path / "pouring_ablation_1d.md").read_text().count("| mode |") == 2
    # the recorded value is the held-out error of the model refitted on the same demonstrations
    from anticipatory.experiments.pouring.database import DEFAULT_DATABASES

    with np.load(DEFAULT_DATABASES[1]) as z:
        C, Y = z["contexts"], z["trajectories"]
    seed = sorted(saved["proxy"]["ours"]["mode"]["3"], key=int)[0]
    with np.load(ck / f"ours_{seed}" / "state.npz") as z:
        S = z["contexts"]
    idx = [int(np.argmin(np.abs(C - s).max(1))) for s in S]
    m = BGMMContextModel(context_bounds=np.array([[0.05, 1.0]])).fit(C[idx], Y[idx], seed=0)
    assert np.degrees(held_out_error(m, C, Y, C[idx])) == rec["proxy"]["ours"]["mode"]["3"][seed]
    # with 2 demonstrations there is one component: both readouts are the same trajectory
    assert saved["proxy"]["ours"]["mode"]["0"] == saved["proxy"]["ours"]["mean"]["0"]
