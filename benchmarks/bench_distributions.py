"""GMR conditioning + quadratic Rényi entropy: batched torch vs a per-point numpy reference.

A K = 10 component mixture over D = 14 dims (7 inputs → 7 outputs) is conditioned at N query
points and the Rényi-2 entropy (Eqs. 7.15–7.16) of each conditional is computed. The reference
is the straightforward per-point numpy implementation (pbdlib style: each query point does its own
solves). Both run in this process on the same data; the script checks they agree and prints the
ratio.

    python benchmarks/bench_distributions.py [--n 10000] [--threads 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from scipy.special import logsumexp

from anticipatory.lfd.distributions import GaussianMixture
from anticipatory.lfd.entropy import renyi2_entropy

K, D, DI = 10, 14, 7


def make_gmm(seed: int = 0):
    rng = np.random.default_rng(seed)
    w = rng.dirichlet(np.ones(K))
    mu = rng.standard_normal((K, D))
    A = rng.standard_normal((K, D, D))
    S = A @ A.transpose(0, 2, 1) / D + 0.1 * np.eye(D)
    return w, mu, S


def numpy_per_point(w, mu, S, X):
    """Reference: for each query point, GMR (responsibilities + conditionals) then H₂."""
    i, o = slice(0, DI), slice(DI, D)
    do = D - DI
    out = np.empty(len(X))
    for n, x in enumerate(X):
        logr = np.empty(K)
        means = np.empty((K, do))
        covs = np.empty((K, do, do))
        for k in range(K):
            Sii, Soi = S[k][i, i], S[k][o, i]
            d = x - mu[k][i]
            sol = np.linalg.solve(Sii, d)
            logr[k] = np.log(w[k]) - 0.5 * (d @ sol + np.linalg.slogdet(Sii)[1] + DI * np.log(2 * np.pi))
            means[k] = mu[k][o] + Soi @ sol
            covs[k] = S[k][o, o] - Soi @ np.linalg.solve(Sii, Soi.T)
        logr -= logsumexp(logr)
        terms = np.empty((K, K))
        for a in range(K):
            for b in range(K):
                Sab = covs[a] + covs[b]
                d = means[a] - means[b]
                terms[a, b] = (logr[a] + logr[b]
                               - 0.5 * (d @ np.linalg.solve(Sab, d) + np.linalg.slogdet(Sab)[1]
                                        + do * np.log(2 * np.pi)))
        out[n] = -logsumexp(terms)
    return out


def torch_batched(gmm: GaussianMixture, X: torch.Tensor) -> torch.Tensor:
    return renyi2_entropy(gmm.condition(list(range(DI)), X))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=10_000, help="query points")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    w, mu, S = make_gmm()
    X = np.random.default_rng(1).standard_normal((args.n, DI))
    gmm = GaussianMixture.from_params(torch.from_numpy(mu), torch.from_numpy(S), weights=torch.from_numpy(w))
    Xt = torch.from_numpy(X)

    torch_batched(gmm, Xt[:10])  # warm-up
    t0 = time.perf_counter()
    h_t = torch_batched(gmm, Xt)
    t_torch = time.perf_counter() - t0
    t0 = time.perf_counter()
    h_np = numpy_per_point(w, mu, S, X)
    t_np = time.perf_counter() - t0
    err = float(np.abs(h_t.numpy() - h_np).max())
    print(f"GMR + Rényi-2, K={K}, D={D} ({DI}→{D - DI}), {args.n} query points, float64, {args.threads} threads")
    print(f"  torch batched   : {t_torch * 1e3:9.1f} ms")
    print(f"  numpy per point : {t_np * 1e3:9.1f} ms")
    print(f"  speed-up ratio  : {t_np / t_torch:9.1f}x   (goal ≥ 20x)   max |Δ| = {err:.2e}")


if __name__ == "__main__":
    main()
