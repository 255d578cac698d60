"""Batched forward kinematics (+ VJP): :mod:`anticipatory.control.robots.compiled_kinematics` vs pytorch-kinematics.

Two chains — the split 21-joint MuJoCo humanoid of :mod:`anticipatory.experiments.ik.humanoid` (42 frames) and
the 7-joint Panda of pybullet_data — at batch sizes 1, 25 (the IK chunk) and 256; float64, one
thread. Per configuration, interleaved repeats of (a) the compiled path, (b) the chain's
``forward_kinematics_tensor`` with its analytical backward (its default), (c) the chain with plain
autograd (``analytical_grad=False``), each timed as forward alone and forward + backward of a
random linear functional of all transforms. Reported: median times and the ratios chain /
compiled (> 1: compiled faster), plus the agreement of the transforms (max |ΔT|) and of the
gradients with plain autograd (max |Δg|, which also shows the chain's analytical backward's
unit-axis error on the humanoid).

    python -m benchmarks.bench_kinematics [--repeats 7] [--json FILE]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from anticipatory.experiments.common import atomic_write_json

BATCHES = (1, 25, 256)


def _chains() -> dict:
    import pybullet_data
    import pytorch_kinematics as pk

    from anticipatory.experiments.ik.humanoid import Humanoid

    urdf = open(f"{pybullet_data.getDataPath()}/franka_panda/panda.urdf", "rb").read()
    return {"humanoid_21dof": Humanoid().chain,
            "panda_7dof": pk.build_chain_from_urdf(urdf).to(dtype=torch.float64)}  # fmt: skip


def _time(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def bench(repeats: int = 7) -> dict:
    """Time every chain × batch × path (module docstring); returns the nested records."""
    from anticipatory.control.robots.compiled_kinematics import TreeKinematics, forward_kinematics

    torch.set_num_threads(1)
    out = {}
    for name, chain in _chains().items():
        tree = TreeKinematics.from_chain(chain)
        n = len(chain.get_joint_parameter_names())
        for B in BATCHES:
            g = torch.Generator().manual_seed(B)
            q = (2 * torch.rand(B, n, generator=g, dtype=torch.float64) - 1).requires_grad_()
            G = torch.randn(chain.forward_kinematics_tensor(q.detach()).shape, generator=g, dtype=torch.float64)
            paths = {
                "compiled": lambda x, c=chain, t=tree: forward_kinematics(c, x, t),
                "chain_analytical": lambda x, c=chain: c.forward_kinematics_tensor(x),
                "chain_autograd": lambda x, c=chain: c.forward_kinematics_tensor(x, analytical_grad=False),
            }
            ref_T = paths["chain_autograd"](q)
            ref_g = torch.autograd.grad((ref_T * G).sum(), q)[0]
            rec = {"agreement": {}}
            inner = max(3, int(200 / (1 + B / 25)))
            times = {p: {"fwd": [], "fwd_bwd": []} for p in paths}
            for p, f in paths.items():  # warm-up (numba compile, allocator)
                (f(q) * G).sum().backward()
                T = f(q)
                rec["agreement"][p] = {
                    "max_abs_dT": float((T - ref_T).detach().abs().max()),
                    "max_abs_dgrad": float((torch.autograd.grad((T * G).sum(), q)[0] - ref_g).abs().max()),
                }
            for _ in range(repeats):
                for p, f in paths.items():
                    with torch.no_grad():
                        times[p]["fwd"].append(_time(lambda f=f, q=q: f(q.detach()), inner))
                    times[p]["fwd_bwd"].append(_time(lambda f=f, q=q, G=G: (f(q) * G).sum().backward(), inner))
            med = {p: {k: statistics.median(v) for k, v in d.items()} for p, d in times.items()}
            rec["median_s"] = med
            rec["ratio_over_compiled"] = {p: {k: med[p][k] / med["compiled"][k] for k in ("fwd", "fwd_bwd")}
                                          for p in paths if p != "compiled"}  # fmt: skip
            out[f"{name}/B={B}"] = rec
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--json", default=None, help="write the records here")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        raise SystemExit("error: --repeats must be >= 1")
    res = bench(args.repeats)
    print(f"{'chain / batch':24s} {'analytical/compiled fwd, fwd+bwd':>34s} {'autograd/compiled fwd, fwd+bwd':>32s}"
          f" {'|Δg| analytical':>16s} {'|Δg| compiled':>14s}")  # fmt: skip
    for k, r in res.items():
        a, b = r["ratio_over_compiled"]["chain_analytical"], r["ratio_over_compiled"]["chain_autograd"]
        print(f"{k:24s} {a['fwd']:16.1f} {a['fwd_bwd']:17.1f} {b['fwd']:15.1f} {b['fwd_bwd']:16.1f}"
              f" {r['agreement']['chain_analytical']['max_abs_dgrad']:16.1e}"
              f" {r['agreement']['compiled']['max_abs_dgrad']:14.1e}")  # fmt: skip
    if args.json:
        atomic_write_json(args.json, res)
    return res


if __name__ == "__main__":
    main()
