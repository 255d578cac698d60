"""BGMM conditional predictive + epistemic Rényi entropy on a state grid: batched torch vs per-point numpy.

The model is a :class:`anticipatory.lfd.bgmm.BayesianGMM` on a 2-D state → 2-D action dataset (the reaching
demonstrations of ``experiments/policies/reaching_2d.py``). On a G × G grid of states (default 100 × 100) it
computes the conditional Student-t predictive (Eqs. 7.6–7.11), its epistemic part moment-matched
to a GMM (7.14, Section 7.3.2) and that GMM's quadratic Rényi entropy (7.15–7.16) — the map of
Fig. 7.2c. The reference is a per-point numpy implementation in the style of pbdlib (a Python
loop over grid points and components, ``np.linalg.inv`` and ``scipy``-free densities), run in the
same process on the same posterior. The script checks both agree and prints the speed ratio
(goal ≥ 20×), and times ``BayesianGMM.fit`` next to scikit-learn's own ``fit``.

    python benchmarks/bench_bgmm.py [--grid 100] [--threads 1] [--repeats 3]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch


def _data(seed: int = 0) -> np.ndarray:
    from anticipatory.experiments.policies.reaching_scene import demonstrate

    rng = np.random.default_rng(seed)
    starts = [[1.0, 2.0], [1.0, 8.5], [5.2, 1.0], [9.0, 1.5], [5.0, 9.0], [2.0, 5.0]]
    demos = [demonstrate(np.array(s), rng) for s in starts]
    return np.concatenate([np.concatenate([x, u], 1) for x, u in demos])


def numpy_reference(skm_params: dict, grid: np.ndarray) -> np.ndarray:
    """Per-point epistemic H₂ (pbdlib style): loops over points and components, explicit inverses."""
    w, m, scale, df = skm_params["w"], skm_params["m"], skm_params["scale"], skm_params["df"]
    K = len(w)
    i, o = [0, 1], [2, 3]
    out = np.empty(len(grid))
    for n, x in enumerate(grid):
        logw = np.empty(K)
        mus, covs = [], []
        for k in range(K):
            S = scale[k]
            Sii_inv = np.linalg.inv(S[np.ix_(i, i)])
            d = x - m[k, i]
            delta2 = d @ Sii_inv @ d
            nu = df[k]
            Din = 2
            logw[k] = (
                math.log(w[k])
                + math.lgamma((nu + Din) / 2)
                - math.lgamma(nu / 2)
                - Din / 2 * math.log(nu * math.pi)
                - 0.5 * math.log(np.linalg.det(S[np.ix_(i, i)]))
                - (nu + Din) / 2 * math.log1p(delta2 / nu)
            )
            mus.append(m[k, o] + S[np.ix_(o, i)] @ Sii_inv @ d)
            schur = S[np.ix_(o, o)] - S[np.ix_(o, i)] @ Sii_inv @ S[np.ix_(i, o)]
            nc = nu + Din
            covs.append(nc / (nc - 2) * delta2 / nc * schur)
        logw -= logw.max()
        pw = np.exp(logw)
        pw /= pw.sum()
        acc = 0.0
        for a in range(K):
            for b in range(K):
                C = covs[a] + covs[b]
                diff = mus[a] - mus[b]
                acc += pw[a] * pw[b] * math.exp(
                    -0.5 * diff @ np.linalg.inv(C) @ diff - 0.5 * math.log(np.linalg.det(2 * math.pi * C))
                )
        out[n] = -math.log(acc)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--n-components", type=int, default=10)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from sklearn.mixture import BayesianGaussianMixture

    from anticipatory.lfd.bgmm import BayesianGMM
    from anticipatory.lfd.entropy import renyi2_entropy

    X = _data()
    # --- fit time: ours (sklearn fit + buffers) vs sklearn alone, best of ``repeats``
    t_sk, t_ours_fit = math.inf, math.inf
    for _ in range(args.repeats):
        t = time.perf_counter()
        BayesianGaussianMixture(n_components=args.n_components, random_state=0).fit(X)
        t_sk = min(t_sk, time.perf_counter() - t)
        t = time.perf_counter()
        model = BayesianGMM(args.n_components, random_state=0).fit(torch.from_numpy(X))
        t_ours_fit = min(t_ours_fit, time.perf_counter() - t)

    ax = np.linspace(0, 10, args.grid)
    grid = np.stack(np.meshgrid(ax, ax, indexing="xy"), -1).reshape(-1, 2)
    gt = torch.from_numpy(grid)

    def ours() -> torch.Tensor:
        with torch.no_grad():
            return renyi2_entropy(model.decompose(gt, [0, 1])[1])

    ours()  # warm-up
    times = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        h_ours = ours()
        times.append(time.perf_counter() - t)
    t_ours = min(times)

    log_w, loc, scale, df = model.predictive_params()
    params = {"w": log_w.exp().numpy(), "m": loc.numpy(), "scale": scale.numpy(), "df": df.numpy()}
    t = time.perf_counter()
    h_ref = numpy_reference(params, grid)
    t_ref = time.perf_counter() - t
    err = float(np.abs(h_ours.numpy() - h_ref).max())
    print(f"data: {X.shape[0]} samples in D = {X.shape[1]}, K = {model.n_fitted_components}, grid {args.grid}²")
    print(f"fit:   BayesianGMM.fit {t_ours_fit * 1e3:8.1f} ms | sklearn fit alone {t_sk * 1e3:8.1f} ms "
          f"| ratio {t_ours_fit / t_sk:5.2f}")
    print(f"map:   torch batched   {t_ours * 1e3:8.1f} ms | numpy per-point {t_ref * 1e3:8.1f} ms "
          f"| speed-up {t_ref / t_ours:6.1f}x (goal >= 20x)")
    print(f"max |H2_ours - H2_ref| = {err:.2e}")
    if err > 1e-6:
        raise SystemExit("torch and numpy epistemic entropies disagree")


if __name__ == "__main__":
    main()
