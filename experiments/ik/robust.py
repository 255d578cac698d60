"""Chance-constrained (robust) inverse kinematics with a second-order cone (Section 3.5.1, Eq. 3.15).

A 3-DoF planar arm must keep its end effector p(q) under a line whose coefficients are uncertain:
with homogeneous coordinates f(q) = [p(q); 1] the constraint is aᵀf(q) ≤ 0, a ~ N(μ, Σ). By Appendix
A.2.5 the chance constraint P(aᵀf(q) ≤ 0) ≥ η (η ≥ 0.5) is

    μᵀf(q) + Ψ⁻¹(η) ‖Σ^{1/2} f(q)‖ ≤ 0  ⇔  g(q) = [Ψ⁻¹(η) Lᵀf(q); −μᵀf(q)] ∈ C_SOC,

with Σ = LLᵀ (so ‖Lᵀf‖ is the standard deviation of aᵀf) and C_SOC the unit second-order cone of
Table 3.1. The thesis writes g(q) = [(Σ^{1/2}f)ᵀ, μᵀf]ᵀ; the factor Ψ⁻¹(η) and the sign of the cone
variable are needed for g(q) ∈ C_SOC to be the chance constraint, and are included here. Problem
(3.15), min_{q ∈ C_q} ‖q − q₀‖² s.t. g(q) ∈ C_SOC, is solved by ALSPG without any cone gradient.

Starting configurations are chosen with the end effector above the line (violating), so the
optimum lies on the cone's boundary and the constraint should hold for a fraction η of sampled
lines. For each solution, 1000 lines a ~ N(μ, Σ) are sampled and the fraction with aᵀf(q*) ≤ 0 is
reported (thesis: ≈ 80% for η = 0.8). A sweep over η shows the calibration.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from statistics import NormalDist

import numpy as np
import torch

from anticipatory.control.projections import Bounds, SecondOrderCone
from anticipatory.control.spg import Constraint, alspg
from anticipatory.experiments.common import experiment_parser, save_results, single_threaded, use_agg
from anticipatory.experiments.ik.planar_arm import end_effector, forward_kinematics

__all__ = ["MU", "SIGMA", "solve_robust_ik", "satisfaction", "main"]

NAME = "ik_robust"
D = torch.float64
MU = torch.tensor([0.3, 1.0, -2.5], dtype=D)  # mean line 0.3 x + y − 2.5 ≤ 0
SIGMA = torch.diag(torch.tensor([0.02, 0.01, 0.05], dtype=D))
ETAS = (0.6, 0.7, 0.8, 0.9, 0.95)


def _homog(q: torch.Tensor) -> torch.Tensor:
    p = end_effector(q)
    return torch.cat([p, torch.ones_like(p[..., :1])], -1)  # (*B, 3)


def solve_robust_ik(q0: torch.Tensor, eta: torch.Tensor) -> torch.Tensor:
    """Solve (3.15) for a batch: ``q0 (B, 3)``, ``eta (B,)`` → ``q* (B, 3)`` (and the result)."""
    L = torch.linalg.cholesky(SIGMA)
    k = torch.tensor([NormalDist().inv_cdf(float(e)) for e in eta], dtype=D).unsqueeze(-1)  # Ψ⁻¹(η) (B, 1)

    def g(q: torch.Tensor) -> torch.Tensor:
        f = _homog(q)
        return torch.cat([k * (f @ L), -(f @ MU).unsqueeze(-1)], -1)  # [Ψ⁻¹(η) Lᵀf ; −μᵀf], (B, 4)

    def cost(q: torch.Tensor) -> torch.Tensor:
        return ((q - q0) ** 2).sum(-1)

    res = alspg(cost, q0.clone(), [Constraint(g, SecondOrderCone(), "chance")], Bounds(-math.pi, math.pi),
                eps=1e-8, eps_con=1e-8, max_inner=2000)  # fmt: skip
    return res


def satisfaction(q: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    """Fraction of ``n`` sampled lines a ~ N(μ, Σ) with aᵀf(q) ≤ 0, per configuration ``q (B, 3)``."""
    L = torch.linalg.cholesky(SIGMA)
    a = MU + torch.randn(n, 3, generator=gen, dtype=D) @ L.T  # (n, 3)
    return ((_homog(q) @ a.T) <= 0).to(D).mean(-1)


def _starts(n: int, gen: torch.Generator) -> torch.Tensor:
    """``n`` random configurations whose end effector violates the mean constraint by a margin."""
    out = []
    while len(out) < n:
        q = (torch.rand(64, 3, generator=gen, dtype=D) * 2 - 1) * torch.tensor([0.6, 1.2, 1.2], dtype=D)
        q[:, 0] += 0.9
        ok = _homog(q) @ MU > 0.3
        out.extend(q[ok])
    return torch.stack(out[:n])


@single_threaded
def main(argv: Sequence[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--starts", type=int, default=20, help="random initial configurations")
    parser.add_argument("--samples", type=int, default=1000, help="sampled lines per solution")
    args = parser.parse_args(argv)
    n_starts, n_samples = (4, 1000) if args.quick else (args.starts, args.samples)
    gen = torch.Generator().manual_seed(args.seed)
    q0 = _starts(n_starts, gen)
    etas = torch.tensor(ETAS, dtype=D)
    # one batch over (η, start): independent problems with their own multipliers and penalties
    q0_b = q0.repeat(len(ETAS), 1)
    eta_b = etas.repeat_interleave(n_starts)
    res = solve_robust_ik(q0_b, eta_b)
    sat = satisfaction(res.x, n_samples, gen).reshape(len(ETAS), n_starts)
    # the exact probability from the Gaussian of aᵀf(q*)
    f = _homog(res.x)
    L = torch.linalg.cholesky(SIGMA)
    z = -(f @ MU) / (f @ L).norm(dim=-1)
    exact = torch.tensor([NormalDist().cdf(float(v)) for v in z], dtype=D).reshape(len(ETAS), n_starts)
    i08 = ETAS.index(0.8)
    metrics = {
        "quick": args.quick, "starts": n_starts, "samples": n_samples, "etas": list(ETAS),
        "satisfaction": {"mean": sat.mean(-1), "std": sat.std(-1) if n_starts > 1 else torch.zeros(len(ETAS))},
        "exact_probability_mean": exact.mean(-1),
        "eta_0.8": {"satisfaction_mean": float(sat[i08].mean()), "thesis": 0.8},
        "converged_fraction": float(res.converged.to(D).mean()),
        "n_f": {"mean": float(res.n_f.to(D).mean()), "std": float(res.n_f.to(D).std())},
        "n_j": {"mean": float(res.n_j.to(D).mean()), "std": float(res.n_j.to(D).std())},
    }  # fmt: skip

    use_agg()
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(9, 3.8))
    gen_plot = torch.Generator().manual_seed(args.seed + 1)
    a = MU + torch.randn(30, 3, generator=gen_plot, dtype=D) @ L.T
    xs = np.linspace(-1, 5, 2)
    for j, ai in enumerate(a.numpy()):
        ax0.plot(xs, -(ai[0] * xs + ai[2]) / ai[1], color="0.8", lw=0.6, label="sampled lines" if j == 0 else None)
    ax0.plot(xs, -(MU[0].item() * xs + MU[2].item()) / MU[1].item(), "k--", lw=1, label="mean line")
    pts0 = forward_kinematics(q0[:1]).numpy()[0]
    pts = forward_kinematics(res.x.reshape(len(ETAS), n_starts, 3)[i08, :1]).numpy()[0]
    ax0.plot(pts0[:, 0], pts0[:, 1], "o-", color="C3", alpha=0.5, label="q₀")
    ax0.plot(pts[:, 0], pts[:, 1], "o-", color="C0", lw=2, label="q*, η = 0.8")
    ax0.set_aspect("equal")
    ax0.set_xlabel("x (m)")
    ax0.set_ylabel("y (m)")
    ax0.set_xlim(-1, 5)
    ax0.set_ylim(-1, 5)
    ax0.legend(fontsize=7)
    ax1.plot([0.5, 1], [0.5, 1], "k:", lw=1, label="η (target)")
    ax1.errorbar(ETAS, sat.mean(-1).numpy(), yerr=metrics["satisfaction"]["std"].numpy(), fmt="o-", label="sampled")
    ax1.set_xlabel("chance-constraint level η (probability)")
    ax1.set_ylabel("fraction of lines satisfied")
    ax1.legend(fontsize=7)
    save_results(args.out, NAME, metrics, fig)
    return metrics


if __name__ == "__main__":
    main()
