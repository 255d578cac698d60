"""Cold start of the first ``ilqr`` call (issue 26, deliverable 5): wall time of the first and second
call in a fresh process, with an empty numba cache (``NUMBA_CACHE_DIR`` a new folder: as after an
install) and with the cache filled (by the background compile the first call starts).

Problem: a damped pendulum (``x = (θ, ω)``, dt = 0.1, T = 20, quadratic costs on plain torch
callables), under ``torch.no_grad()``; ``import`` time is measured separately (it is torch's).
Each measurement runs in its own interpreter; the machine may be shared, so these are wall times
on the machine at hand (the report states its core count).

    python benchmarks/bench_cold_start.py [--json docs/results/bench_cold_start.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
import torch
from anticipatory.control.ilqr import ilqr
t1 = time.perf_counter()
dt = 0.1
def f(x, u):
    om2 = x[..., 1] + dt * (-9.81 * torch.sin(x[..., 0]) - 0.2 * x[..., 1] + u[..., 0])
    return torch.stack([x[..., 0] + dt * om2, om2], -1)
def lt(x, u, t):
    return 0.05 * u[..., 0] ** 2 + 0.1 * (x[..., 0] - 0.8) ** 2
def lT(x):
    return 10 * (x[..., 0] - 0.8) ** 2 + x[..., 1] ** 2
kw = json.loads(sys.argv[1])
x0, u0 = torch.zeros(2, dtype=torch.float64), torch.zeros(20, 1, dtype=torch.float64)
with torch.no_grad():
    t2 = time.perf_counter(); r1 = ilqr(f, lt, lT, x0, u0, **kw); t3 = time.perf_counter()
    r2 = ilqr(f, lt, lT, x0, u0, **kw); t4 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "first_call_s": t3 - t2, "second_call_s": t4 - t3,
                  "first_recursion": r1.recursion, "second_recursion": r2.recursion, "cost": float(r1.cost)}))
"""

CHECK = "from anticipatory.control import compiled; print(int(compiled._cached_on_disk()))"


def _run(code: str, args: list[str], env: dict) -> str:
    return subprocess.run([sys.executable, "-c", code, *args], env=env, capture_output=True, text=True,
                          check=True).stdout.strip().splitlines()[-1]  # fmt: skip


def _wait_cached(env: dict, timeout: float = 600.0) -> float:
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout and _run(CHECK, [], env) != "1":
        time.sleep(2.0)
    return time.perf_counter() - t0


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    rows = []
    cases = [("single shooting", {}), ("single shooting, |u| <= 2", {"u_lower": -2.0, "u_upper": 2.0}),
             ("multiple shooting", {"shooting": "multiple"})]  # fmt: skip
    for name, kw in cases:
        with tempfile.TemporaryDirectory() as cache:
            env = dict(os.environ, NUMBA_CACHE_DIR=cache, OMP_NUM_THREADS="1")
            env.pop("ANTICIPATORY_COMPILE", None)
            cold = json.loads(_run(CHILD, [json.dumps(kw)], env))
            waited = _wait_cached(env)  # the background compile the first call started
            warm = json.loads(_run(CHILD, [json.dumps(kw)], env))
        rows.append({"case": name, "options": kw, "empty_cache": cold, "filled_cache": warm,
                     "background_compile_left_s": waited})  # fmt: skip
        print(f"{name:28s} empty cache: first call {cold['first_call_s']:.2f} s ({cold['first_recursion']}), "
              f"second {cold['second_call_s']:.3f} s | cache filled: first {warm['first_call_s']:.2f} s "
              f"({warm['first_recursion']}) | import {cold['import_s']:.1f} s")  # fmt: skip
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"cores": os.cpu_count(), "rows": rows}, fh, indent=1)


if __name__ == "__main__":
    main()
