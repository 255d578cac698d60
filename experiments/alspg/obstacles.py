"""Motion planning among rotated, scaled rectangles: projections vs plain constraints (Section 3.5.3).

Reproduces Table 3.3 / Fig. 3.5. A 2D double-integrator point car (``anticipatory.control.dynamics.
double_integrator(2, dt)``, state ``[p, ṗ]`` (4), control p̈ (2)) goes from rest at ``x_0`` to the
target state ``x_G`` (position, zero velocity) in ``T`` steps, minimising the cost of Section 3.5.3

    c(x, u) = 1e−1 ‖x_T − x_G‖² + 1e−4 ‖u‖²,

while every position p_t stays outside 4 rotated, scaled rectangles. Three solvers:

- ``alspg_proj``: ALSPG (Algorithm 3) with each rectangle as a projection constraint
  p_t ∈ C_outᵢ (Eq. 3.13 in the rectangle's frame, Section 3.4.2), gradient by (3.8) with the
  adjoint recursion (3.11–3.12);
- ``slsqp_proj``: the same augmented Lagrangian (3.7), the same multiplier/penalty updates, with
  scipy's SLSQP as the subproblem solver (given the same analytic gradient);
- ``alspg_woproj``: ALSPG with each rectangle as a plain inequality constraint
  gᵢ(p_t) = minₖ (wₖ − |yₖ|) ≤ 0 (y the position in the rectangle's frame; g ≤ 0 ⇔ outside),
  turned into equalities by Theorem 1 (max(0, gᵢ(p_t)) = 0 for every t); its gradient is
  needed and obtained by autograd.

Five settings (random rectangles between start and goal, seeded). Reported: wall-clock convergence
time, n_f and n_j per solver (mean ± std over settings), final cost and constraint violation.

Each solver stops by its own test here (ALSPG: projected gradient ≤ ``eps`` and violation ≤
``eps_con``; SLSQP: its ``ftol``). ``benchmarks/bench_alspg.py`` compares them under one rule
instead (:class:`FirstHit`, :class:`Tracker`): the time, n_f and n_j until a solver's iterate first
has cost within 1 % of a per-setting reference optimum and violation ≤ 1e-3 (``FAIR_OPTS``,
``SLSQP_FAIR``; see that module's docstring).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from anticipatory.control.dynamics import double_integrator
from anticipatory.control.projections import rectangle
from anticipatory.control.shooting import TrajectoryConstraint, linear_dynamics, solve_shooting
from anticipatory.experiments.common import experiment_parser, save_results, single_threaded, use_agg

__all__ = [
    "Setting", "make_settings", "solve_alspg", "solve_slsqp", "FirstHit", "Tracker", "Reached", "main",
    "FAIR_OPTS", "SLSQP_FAIR",
]  # fmt: skip

NAME = "obstacles"
D = torch.float64
THESIS = {  # Table 3.3: time (ms), n_f, n_j (mean, std)
    "alspg_proj": {"time_ms": (392.0, 66.2), "n_f": (332.0, 60.6), "n_j": (187.8, 34.6)},
    "slsqp_proj": {"time_ms": (679.0, 260.0), "n_f": (438.4, 200.7), "n_j": (389.2, 164.3)},
    "alspg_woproj": {"time_ms": (2780.0, 530.9), "n_f": (571.8, 109.9), "n_j": (399.0, 93.9)},
}
SOLVERS = tuple(THESIS)


class Setting:
    """One obstacle setting: 4 rectangles (centres ``(4, 2)``, half-lengths ``(4, 2)``, angles ``(4,)``)."""

    def __init__(self, centers: np.ndarray, half: np.ndarray, angles: np.ndarray, T: int = 50, dt: float = 0.1):
        self.centers, self.half, self.angles = centers, half, angles
        self.T, self.dt = T, dt
        self.A, self.B = double_integrator(2, dt)
        self.f, self.jac = linear_dynamics(self.A, self.B)
        self.x0 = torch.tensor([0.0, 0.0, 0.0, 0.0], dtype=D)
        self.xg = torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=D)
        self.sets = [
            rectangle(torch.tensor(c), torch.tensor(h), float(a), inside=False)
            for c, h, a in zip(centers, half, angles)
        ]
        R = [np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]) for a in angles]
        self.rot = torch.tensor(np.stack(R), dtype=D)  # (4, 2, 2)

    def cost(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``x (*B, T, 4)``, ``u (*B, T, 2)`` → ``(*B,)``."""
        return 1e-1 * ((x[..., -1, :] - self.xg) ** 2).sum(-1) + 1e-4 * (u**2).sum((-1, -2))

    def proj_constraints(self) -> list[TrajectoryConstraint]:
        return [TrajectoryConstraint(lambda x, u: x[..., :2], s, f"rect{i}") for i, s in enumerate(self.sets)]

    def plain_g(self, i: int):
        """gᵢ(p) = minₖ (wₖ − |yₖ|), y = Rᵢᵀ(p − cᵢ): ≤ 0 iff p is outside rectangle i. ``(*, 2) -> (*,)``."""
        c = torch.tensor(self.centers[i], dtype=D)
        w = torch.tensor(self.half[i], dtype=D)
        R = self.rot[i]

        def g(p: torch.Tensor) -> torch.Tensor:
            y = (p - c) @ R  # Rᵀ(p − c) for row vectors
            return (w - y.abs()).amin(-1)

        return g

    def plain_constraints(self) -> list[TrajectoryConstraint]:
        from anticipatory.control.projections import ZeroSet

        out = []
        for i in range(len(self.sets)):
            g = self.plain_g(i)
            # Theorem 1, one equality per time step: max(0, gᵢ(p_t)) = 0, t = 1..T
            out.append(TrajectoryConstraint(lambda x, u, g=g: torch.relu(g(x[..., :2])), ZeroSet(), f"rect{i}"))
        return out

    def violation(self, x: torch.Tensor) -> float:
        """Largest penetration depth into any rectangle, over the trajectory ``(T, 4)``."""
        return max(float(torch.relu(self.plain_g(i)(x[..., :2])).max()) for i in range(len(self.sets)))


def make_settings(n: int, seed: int, T: int = 50) -> list[Setting]:
    """``n`` random settings of 4 rectangles spread along the diagonal from (0, 0) to (1, 1)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        s = np.sort(rng.uniform(0.2, 0.8, 4))
        centers = np.stack([s, s], -1) + rng.normal(0, 0.08, (4, 2))
        half = rng.uniform(0.04, 0.12, (4, 2))
        angles = rng.uniform(-math.pi / 4, math.pi / 4, 4)
        out.append(Setting(centers, half, angles, T))
    return out


OPTS = dict(eps=1e-5, eps_con=1e-3, eps_delta=1e-6, max_outer=30, max_inner=300)
# Options for the common stopping rule (bench_alspg): the same inner test as OPTS (eps shapes the
# path: it decides when the multipliers are updated), but the solvers' own termination tightened
# (eps_con 1e-6, more outer iterations) so that they run on until the common rule stops them.
FAIR_OPTS = dict(eps=1e-5, eps_con=1e-6, eps_delta=1e-12, max_outer=50, max_inner=300)
SLSQP_FAIR = dict(max_outer=50, eps_con=1e-6)


class Reached(Exception):
    """Raised by a :class:`Tracker` with ``stop=True`` at the first iterate that meets its rule."""


@dataclass(frozen=True)
class FirstHit:
    """The common stopping rule: cost − c_ref ≤ ``rel_tol``·|c_ref| and violation ≤ ``viol_tol``.

    Args:
        c_ref: reference optimal cost of the setting; rel_tol: relative cost tolerance (1 %);
        viol_tol: largest admissible constraint violation (penetration depth, m).
    """

    c_ref: float
    rel_tol: float = 0.01
    viol_tol: float = 1e-3

    def __post_init__(self) -> None:
        if not math.isfinite(self.c_ref):
            raise ValueError(f"c_ref must be finite, got {self.c_ref!r}")
        if not (self.rel_tol >= 0 and self.viol_tol >= 0):
            raise ValueError(f"rel_tol and viol_tol must be >= 0, got {self.rel_tol!r}, {self.viol_tol!r}")

    def met(self, cost: float, violation: float) -> bool:
        return cost - self.c_ref <= self.rel_tol * abs(self.c_ref) and violation <= self.viol_tol

    def first(self, trace: Sequence[Sequence[float]]) -> int | None:
        """Index of the first row ``(t, n_f, n_j, cost, violation)`` of ``trace`` that meets the rule."""
        for i, row in enumerate(trace):
            if self.met(row[3], row[4]):
                return i
        return None


class Tracker:
    """Records ``(t_s, n_f, n_j, cost, violation)`` at every iterate of a solve (the cost curve).

    ``t_s`` excludes the tracker's own work (its rollout, cost and violation evaluations are timed
    and subtracted), so every solver is timed alike. ``rules`` maps names to :class:`FirstHit`
    rules; the first iterate that meets each is kept in ``hits[name]`` (time_ms, n_f, n_j, cost,
    violation, iterate index). With ``stop=True`` the tracker raises :class:`Reached` once every
    rule has been met, and with ``max_time_s`` once that much (tracked) time has passed; the
    ``solve_*`` functions catch it and end the solve there.
    """

    def __init__(
        self,
        setting: Setting,
        rules: dict[str, FirstHit] | None = None,
        stop: bool = False,
        max_time_s: float = math.inf,
    ) -> None:
        if stop and not rules:
            raise ValueError("stop=True needs rules")
        self.setting, self.rules, self.stop, self.max_time_s = setting, dict(rules or {}), stop, max_time_s
        self.start()

    def start(self) -> None:
        self.t0, self.overhead = time.perf_counter(), 0.0
        self.trace: list[tuple[float, int, int, float, float]] = []
        self.hits: dict[str, dict] = {}
        self.timed_out = False

    def elapsed(self) -> float:
        """Seconds since :meth:`start`, less the tracker's own time."""
        return time.perf_counter() - self.t0 - self.overhead

    def record(self, u: torch.Tensor, n_f: int, n_j: int) -> None:
        """One iterate, controls ``u (T, 2)`` with the solver's counters so far."""
        t_in = time.perf_counter()
        t = t_in - self.t0 - self.overhead
        from anticipatory.control.shooting import rollout

        st = self.setting
        with torch.no_grad():
            x = rollout(st.f, st.x0, u)
            c = float(st.cost(x, u))
        v = st.violation(x)
        self.trace.append((t, int(n_f), int(n_j), c, v))
        for name, rule in self.rules.items():
            if name not in self.hits and rule.met(c, v):
                self.hits[name] = {"time_ms": 1e3 * t, "n_f": int(n_f), "n_j": int(n_j), "cost": c,
                                   "violation": v, "iterate": len(self.trace) - 1}  # fmt: skip
        self.overhead += time.perf_counter() - t_in
        if self.stop and len(self.hits) == len(self.rules):
            raise Reached
        if t > self.max_time_s:
            self.timed_out = True
            raise Reached


def _tracked(tracker: Tracker | None, out: dict) -> dict:
    """A solve's result with the tracker's trace and first hits (``time_ms`` etc. at the stop)."""
    if tracker is None:
        return out
    out["trace"] = tracker.trace
    out["hits"] = tracker.hits
    out["timed_out"] = tracker.timed_out
    if "time_ms" not in out:  # stopped by the tracker: the last recorded iterate
        t, n_f, n_j, c, v = tracker.trace[-1]
        out.update({"time_ms": 1e3 * t, "n_f": n_f, "n_j": n_j, "cost": c, "violation": v})
    return out


@torch.no_grad()  # timed solves: no graph-connected final pass (issue 15)
def solve_alspg(setting: Setting, projections: bool, tracker: Tracker | None = None, **opts: float) -> dict:
    """ALSPG on ``setting`` (options ``OPTS`` updated by ``opts``); ``tracker`` records every inner
    iterate (and may stop the solve, see :class:`Tracker`)."""
    cons = setting.proj_constraints() if projections else setting.plain_constraints()
    u0 = torch.zeros(1, setting.T, 2, dtype=D)
    options = {**OPTS, **opts}
    if tracker is not None:
        T = setting.T
        options["iterate_callback"] = lambda z, nf, nj: tracker.record(z[0].reshape(T, 2), nf[0], nj[0])
        tracker.start()
    t0 = time.perf_counter()
    try:
        res = solve_shooting(setting.f, setting.x0[None], u0, setting.cost, cons, jacobians=setting.jac, **options)
    except Reached:
        return _tracked(tracker, {"converged": False})
    dt = time.perf_counter() - t0 if tracker is None else tracker.elapsed()
    return _tracked(tracker, {
        "time_ms": 1e3 * dt, "n_f": int(res.n_f[0]), "n_j": int(res.n_j[0]), "cost": float(res.cost[0]),
        "converged": bool(res.converged[0]), "violation": setting.violation(res.x[0]),
        "path": res.x[0, :, :2].numpy(),
    })  # fmt: skip


def solve_slsqp(
    setting: Setting, max_outer: int = 30, eps_con: float = 1e-3, tracker: Tracker | None = None
) -> dict:
    """Augmented Lagrangian (3.7) with the updates of Algorithm 3 and scipy SLSQP subproblems;
    ``tracker`` records every SLSQP iterate (scipy's ``callback``) and may stop the solve."""
    from scipy.optimize import minimize

    from anticipatory.control.shooting import adjoint_vjp, rollout

    T = setting.T
    sets = setting.sets
    A = setting.A.expand(T, 4, 4)
    B = setting.B.expand(T, 4, 2)
    lam = [torch.zeros(T, 2, dtype=D) for _ in sets]
    rho = np.full(len(sets), 0.1)
    counters = {"n_f": 0, "n_j": 0}

    def al_terms(u: torch.Tensor):
        x = rollout(setting.f, setting.x0, u)  # (T, 4)
        rs = []
        for i, s in enumerate(sets):
            v = x[:, :2] + lam[i] / rho[i]
            rs.append(v - s.project(v))
        return x, rs

    def fun_and_grad(uf: np.ndarray):
        u = torch.tensor(uf, dtype=D).reshape(T, 2).requires_grad_(False)
        counters["n_f"] += 1
        counters["n_j"] += 1  # SLSQP asks value and gradient together
        x, rs = al_terms(u)
        xl = x.clone().requires_grad_(True)
        ul = u.clone().requires_grad_(True)
        c = setting.cost(xl, ul)
        val = float(c.detach()) + sum(0.5 * rho[i] * float((r**2).sum()) for i, r in enumerate(rs))
        gx, gu = torch.autograd.grad(c, (xl, ul))
        for i, r in enumerate(rs):  # Eq. (3.8)
            gx = gx.clone()
            gx[:, :2] += rho[i] * r
        grad = adjoint_vjp(A, B, gx) + gu  # Eqs. (3.11–3.12)
        return val, grad.reshape(-1).numpy()

    uf = np.zeros(T * 2)
    cb = None
    if tracker is not None:

        def cb(xk: np.ndarray) -> None:
            tracker.record(torch.tensor(xk, dtype=D).reshape(T, 2), counters["n_f"], counters["n_j"])

        tracker.start()
    t0 = time.perf_counter()
    x_init = rollout(setting.f, setting.x0, torch.zeros(T, 2, dtype=D))
    v_old = np.array([float((x_init[:, :2] - s.project(x_init[:, :2])).norm()) for s in sets])
    converged = False
    for _ in range(max_outer):
        try:
            sol = minimize(
                fun_and_grad, uf, jac=True, method="SLSQP", callback=cb, options={"maxiter": 500, "ftol": 1e-10}
            )
        except Reached:
            return _tracked(tracker, {"converged": False})
        uf = sol.x
        u = torch.tensor(uf, dtype=D).reshape(T, 2)
        x = rollout(setting.f, setting.x0, u)
        counters["n_f"] += 1
        v_new = np.zeros(len(sets))
        viol = 0.0
        for i, s in enumerate(sets):
            g = x[:, :2]
            v = g + lam[i] / rho[i]
            pv = s.project(v)
            v_new[i] = float((g - pv).norm())
            lam[i] = rho[i] * (v - pv)
            viol = max(viol, float((g - s.project(g)).abs().max()))
        rho = np.where(v_new <= 0.5 * v_old, rho, 10 * rho)  # same τ as alspg's default
        v_old = v_new
        if viol <= eps_con and sol.success:
            converged = True
            break
    dt = time.perf_counter() - t0 if tracker is None else tracker.elapsed()
    u = torch.tensor(uf, dtype=D).reshape(T, 2)
    x = rollout(setting.f, setting.x0, u)
    return _tracked(tracker, {
        "time_ms": 1e3 * dt, "n_f": counters["n_f"], "n_j": counters["n_j"],
        "cost": float(setting.cost(x, u)), "converged": converged, "violation": setting.violation(x),
        "path": x[:, :2].numpy(),
    })  # fmt: skip


def _stats(v: Sequence[float]) -> dict:
    a = np.asarray(v, dtype=float)
    return {"mean": float(a.mean()), "std": float(a.std())}


@single_threaded
def main(argv: Sequence[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--settings", type=int, default=5, help="number of obstacle settings")
    parser.add_argument("--repeats", type=int, default=3, help="timing repeats (minimum time kept)")
    args = parser.parse_args(argv)
    n_set, T, repeats = (2, 30, 1) if args.quick else (args.settings, 50, args.repeats)
    settings = make_settings(n_set, args.seed, T)
    runs: dict[str, list[dict]] = {s: [] for s in SOLVERS}
    for st in settings:
        for name in SOLVERS:
            best = None
            for _ in range(repeats):
                if name == "slsqp_proj":
                    r = solve_slsqp(st)
                else:
                    r = solve_alspg(st, projections=(name == "alspg_proj"))
                if best is None or r["time_ms"] < best["time_ms"]:
                    best = r
            runs[name].append(best)
    summary = {
        name: {k: _stats([r[k] for r in runs[name]]) for k in ("time_ms", "n_f", "n_j", "cost", "violation")}
        for name in SOLVERS
    }
    for name in SOLVERS:
        summary[name]["converged"] = sum(r["converged"] for r in runs[name]) / len(runs[name])
    ratios = {
        "slsqp_over_alspg_proj": summary["slsqp_proj"]["time_ms"]["mean"] / summary["alspg_proj"]["time_ms"]["mean"],
        "woproj_over_alspg_proj": summary["alspg_woproj"]["time_ms"]["mean"]
        / summary["alspg_proj"]["time_ms"]["mean"],
    }
    metrics = {
        "quick": args.quick, "horizon": T, "settings": n_set, "summary": summary, "time_ratios": ratios,
        "thesis": THESIS,
        "runs": {k: [{kk: vv for kk, vv in r.items() if kk != "path"} for r in v] for k, v in runs.items()},
    }  # fmt: skip

    use_agg()
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle as Patch

    fig, axes = plt.subplots(1, n_set, figsize=(3.2 * n_set, 3.2), squeeze=False)
    colors = {"alspg_proj": "C0", "slsqp_proj": "C1", "alspg_woproj": "C2"}
    for ax, st, k in zip(axes[0], settings, range(n_set)):
        for c, h, a in zip(st.centers, st.half, st.angles):
            R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
            corner = c + R @ (-h)
            ax.add_patch(Patch(corner, 2 * h[0], 2 * h[1], angle=math.degrees(a), color="0.6"))
        for name in SOLVERS:
            p = runs[name][k]["path"]
            ax.plot(p[:, 0], p[:, 1], ".-", ms=2, color=colors[name], label=name)
        ax.plot(*st.x0[:2].numpy(), "ks", label="start")
        ax.plot(*st.xg[:2].numpy(), "r*", ms=10, label="goal")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_xlim(-0.1, 1.1)
        ax.set_ylim(-0.1, 1.1)
        ax.set_title(f"setting {k}")
    axes[0, 0].add_patch(Patch((0, 0), 0, 0, color="0.6", label="obstacle"))
    axes[0, 0].legend(fontsize=6)
    save_results(args.out, NAME, metrics, fig)
    return metrics


if __name__ == "__main__":
    main()
