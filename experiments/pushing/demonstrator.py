"""Scripted demonstrator of the pushing demonstrations of Section 6.1.6 → ``data/pushing_demos.npz``.

The thesis collected 3 human demonstrations through an interface, ending at ``[15, -10 cm, -π/2]``,
``[0, -20 cm, π/2]`` and ``[15, -15 cm, π/2]`` with ``N_s = 0, 1, 2`` face switches. We replace the
person by a scripted teleoperation in the pusher-slider model (Appendix A.1,
:data:`anticipatory.control.pushing.PUSHING_PARAMS`, ``dt = 0.05`` s), i.e. what a person would do with a
joystick that commands the pusher velocity in the slider frame:

1. *transit* (separation): retreat from the current face to a stand-off square 1 cm outside the
   slider, go around its corners to the chosen face, stop in front of the chosen contact point;
2. *approach* along the face normal until contact;
3. *push* with a constant velocity ``(v_n, v_t)`` in the face frame for a duration;
4. after the last push, stop and rest (the demonstrations are padded at rest to a common horizon).

Accelerations are the velocity-command differences clipped to ``a_max`` (the control ``ũ``).
The few free numbers of each script (contact offsets, push durations, tangential velocity) are
fitted with Nelder–Mead so that the demonstration ends near the thesis's pose; the face order is
chosen among the candidates by the same fit. The achieved final poses (the k-NN keys) are stored.

Run ``python -m anticipatory.experiments.pushing.demonstrator [--out data/pushing_demos.npz]`` (a few minutes).

Schema of the ``.npz`` (also in ``data/README.md``):

- ``x`` ``(n_d, T+1, 7)`` float64: states ``[x, y, θ, x_f, y_f, v_x, v_y]`` (m, rad, m/s; pusher
  position and velocity in the slider frame);
- ``u`` ``(n_d, T, 2)`` float64: pusher accelerations in the slider frame (m/s²);
- ``dt`` ``()`` float64 (s); ``requested`` ``(n_d, 3)``: the thesis's target poses;
- ``n_switches`` ``(n_d,)`` int64; ``faces`` ``(n_d, 3)`` int64 face order (−1 padded;
  0 left, 1 bottom, 2 right, 3 top); ``script`` ``(n_d, 9)`` float64 fitted script parameters
  (per push: contact offset [m], duration [s], tangential velocity [m/s]; NaN padded);
- ``params`` ``(4,)`` float64: ``r_s, r_p, μ_p, c`` of the model; ``version`` ``()`` int64.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from anticipatory.control.dynamics import (
    FACE_ANGLES,
    PusherSliderParams,
    PushMode,
    contact_motion,
    pusher_slider_mode,
    pusher_slider_step,
)
from anticipatory.control.pushing import PUSHING_DT, PUSHING_PARAMS, initial_state
from anticipatory.experiments.pushing.demos import DEMO_PATH

__all__ = [
    "DEMO_TARGETS",
    "Push",
    "script_rollout",
    "fit_demo",
    "make_demos",
    "main",
]

VERSION = 1
#: Section 6.1.6: the 3 demonstrated final poses and their numbers of face switches.
DEMO_TARGETS = ((0.15, -0.10, -math.pi / 2, 0), (0.0, -0.20, math.pi / 2, 1), (0.15, -0.15, math.pi / 2, 2))
V_PUSH = 0.04  # pushing speed along the face normal [m/s]
V_MOVE = 0.06  # transit speed [m/s]
A_MAX = 0.4  # acceleration limit of the joystick [m/s²]
GAP = 0.01  # stand-off distance of the transit square [m]
HORIZON = None  # common horizon: the longest script plus REST steps at rest
REST = 10
MIN_PUSH = 0.5  # shortest push [s]
MAX_PUSH = math.inf  # longest push [s]


@dataclass(frozen=True)
class Push:
    """One push of a script: face (0 left, 1 bottom, 2 right, 3 top), contact offset ``p_y`` along
    the face [m], duration [s], tangential velocity ``v_t`` in the face frame [m/s]."""

    face: int
    offset: float
    duration: float
    v_t: float = 0.0


def _np_step(x: np.ndarray, u: np.ndarray, dt: float, params: PusherSliderParams, mode_only: bool = False):
    """Scalar NumPy copy of :func:`anticipatory.control.dynamics.pusher_slider_step` (Eq. A.3), about 100x faster
    than the torch op chain for one state; used only inside the script fit (the stored
    demonstrations are re-simulated with the torch model, and a test checks both agree)."""
    xf, yf, vx, vy = x[3], x[4], x[5], x[6]
    face = int(np.argmax([-xf, -yf, xf, yf]))  # contact_face
    tf = face * math.pi / 2
    cf, sf = math.cos(tf), math.sin(tf)
    p_x, p_y = cf * xf + sf * yf, -sf * xf + cf * yf
    v_n, v_t = cf * vx + sf * vy, -sf * vx + cf * vy
    mu, c2, xc = params.mu_p, params.c**2, -params.r_s
    yc = min(max(p_y, -params.r_s), params.r_s)
    g_up = (mu * c2 - xc * yc + mu * xc**2) / (c2 + yc**2 - mu * xc * yc)
    g_dn = (-mu * c2 - xc * yc - mu * xc**2) / (c2 + yc**2 + mu * xc * yc)
    touching = (-p_x <= params.r_s + params.r_p + params.contact_tol) and abs(p_y) <= params.r_s
    if mode_only:
        return touching and v_n > 0  # in contact (not separation)
    if touching and v_n > 0:
        if v_t > g_up * v_n:
            w_n, w_t = v_n, g_up * v_n
        elif v_t < g_dn * v_n:
            w_n, w_t = v_n, g_dn * v_n
        else:
            w_n, w_t = v_n, v_t
    else:
        w_n = w_t = 0.0
    out = contact_motion(w_n, w_t, v_n, v_t, yc, cf, sf, math.cos(x[2]), math.sin(x[2]), params)
    return x + dt * np.array([*out, u[0], u[1]])


def _rot(face: int) -> np.ndarray:
    a = FACE_ANGLES[face]
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def _transit_waypoints(q: np.ndarray, face_from: int | None, face_to: int, offset: float, h: float) -> list:
    """Way-points in F_s from ``q`` around the stand-off square (half width ``h``) to the stand-off
    point of ``face_to`` at ``offset``."""
    goal = _rot(face_to) @ np.array([-h, offset])
    if face_from is None or face_from == face_to:
        return [goal]
    pts = [_rot(face_from) @ np.array([-h, (np.linalg.inv(_rot(face_from)) @ q)[1]])]  # retreat
    # corners between consecutive faces: corner between face f and f+1 (counter-clockwise order
    # left(0) → bottom(1) → right(2) → top(3) is clockwise in F_s: left (-x), bottom (-y), ...)
    corners = {(0, 1): (-h, -h), (1, 2): (h, -h), (2, 3): (h, h), (3, 0): (-h, h)}
    fwd = (face_to - face_from) % 4
    step = 1 if fwd <= 2 else -1
    f = face_from
    while f != face_to:
        g = (f + step) % 4
        key = (f, g) if step == 1 else (g, f)
        pts.append(np.array(corners[key]))
        f = g
    pts.append(goal)
    return pts


def script_rollout(
    pushes: list[Push],
    params: PusherSliderParams = PUSHING_PARAMS,
    dt: float = PUSHING_DT,
    horizon: int | None = HORIZON,
    fast: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Run a script in the model; returns ``x (T+1, 7)`` and ``u (T, 2)`` (``T = horizon``, or the
    script's own length when ``horizon`` is None). Raises ``ValueError`` if it does not fit.
    ``fast`` steps the NumPy copy of the dynamics (for the fit) instead of the torch model."""
    x = initial_state(params=params).numpy()
    xs, us = [x], []
    h = params.r_s + params.r_p + GAP
    face_prev: int | None = None
    phases: list[tuple] = []
    for p in pushes:
        phases.append(("transit", face_prev, p))
        phases.append(("approach", p))
        phases.append(("push", p))
        face_prev = p.face
    phases.append(("stop",))

    def step(v_cmd: np.ndarray) -> None:
        nonlocal x
        a = np.clip((v_cmd - x[5:7]) / dt, -A_MAX, A_MAX)
        if fast:
            x = _np_step(x, a, dt, params)
        else:
            x = pusher_slider_step(torch.from_numpy(x), torch.from_numpy(a), dt, params).numpy()
        xs.append(x)
        us.append(a)

    def in_contact() -> bool:
        if fast:
            return bool(_np_step(x, x[5:7], dt, params, mode_only=True))
        return int(pusher_slider_mode(torch.from_numpy(x), params)) != int(PushMode.SEPARATION)

    limit = 4000
    for ph in phases:
        if ph[0] == "transit":
            q = x[3:5]
            for wp in _transit_waypoints(q, ph[1], ph[2].face, ph[2].offset, h):
                while True:
                    d = wp - x[3:5]
                    dist = float(np.linalg.norm(d))
                    if dist < 1e-3:
                        break
                    # decelerate into the way-point: speed ≤ sqrt(2 a dist)
                    speed = min(V_MOVE, math.sqrt(2 * A_MAX * 0.5 * dist), dist / dt)
                    step(d / dist * speed)
                    if len(us) > limit:
                        raise ValueError("transit did not reach its way-point")
        elif ph[0] == "approach":
            n_in = _rot(ph[1].face) @ np.array([1.0, 0.0])  # inward normal in F_s
            while not in_contact():
                step(n_in * V_PUSH)
                if len(us) > limit:
                    raise ValueError("approach did not reach the face")
        elif ph[0] == "push":
            v_cmd = _rot(ph[1].face) @ np.array([V_PUSH, ph[1].v_t])
            for _ in range(max(0, int(round(ph[1].duration / dt)))):
                step(v_cmd)
        else:  # stop
            while float(np.linalg.norm(x[5:7])) > 1e-9:
                step(np.zeros(2))
    T = len(us)
    if horizon is not None:
        if T > horizon:
            raise ValueError(f"script needs {T} steps, more than the horizon {horizon}")
        while len(us) < horizon:
            step(np.zeros(2))
    return torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(us))


def _pose_error(x_final: torch.Tensor, target: np.ndarray, r_s: float) -> float:
    e = x_final[:3].numpy() - target
    e[2] = math.atan2(math.sin(e[2]), math.cos(e[2])) * r_s  # rotation as arc length on the slider
    return float(e @ e)


def _build(faces: tuple[int, ...], theta: np.ndarray, r_s: float) -> list[Push]:
    pushes = []
    for i, f in enumerate(faces):
        off, dur, vt = theta[3 * i : 3 * i + 3]
        # every push lasts at least MIN_PUSH so that a script with N_s switches really has them
        pushes.append(Push(f, float(np.clip(off, -0.9 * r_s, 0.9 * r_s)), float(np.clip(dur, MIN_PUSH, MAX_PUSH)),
                           float(np.clip(vt, -V_PUSH, V_PUSH))))  # fmt: skip
    return pushes


def fit_demo(
    target: tuple[float, float, float], faces: tuple[int, ...], params: PusherSliderParams = PUSHING_PARAMS,
    starts: int = 3, seed: int = 0, maxfev: int = 300, init: np.ndarray | None = None,
) -> tuple[list[Push], float]:
    """Fit offsets, durations and tangential velocities of a face order to reach ``target``.

    Returns the script and its error ``‖(Δx, Δy, r_s Δθ)‖`` [m]."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(seed)
    tgt = np.asarray(target, dtype=float)

    def loss(theta: np.ndarray) -> float:
        try:
            xT = script_rollout(_build(faces, theta, params.r_s), params, horizon=None, fast=True)[0][-1]
        except ValueError:
            return 1.0
        return _pose_error(xT, tgt, params.r_s)

    best = (None, math.inf)
    for i in range(starts):
        th0 = []
        for _f in faces:
            th0 += [rng.uniform(-0.7, 0.7) * params.r_s, rng.uniform(1.0, 3.5), 0.0]
        if init is not None and i == 0:
            th0 = list(init)
        res = minimize(loss, np.array(th0), method="Nelder-Mead",
                       options={"maxfev": maxfev, "xatol": 1e-4, "fatol": 1e-8})  # fmt: skip
        if res.fun < best[1]:
            best = (res.x, float(res.fun))
    return _build(faces, best[0], params.r_s), math.sqrt(best[1])


def make_demos(
    params: PusherSliderParams = PUSHING_PARAMS, starts: int = 3, maxfev: int = 300, verbose: bool = True,
    orders: list[list[tuple[int, ...]]] | None = None,
) -> dict:
    """Fit the three scripts of :data:`DEMO_TARGETS` (face orders starting on the left face)."""
    scripts, faces_all, script_all, errs = [], [], [], []
    for i, (*tgt, ns) in enumerate(DEMO_TARGETS):
        # face orders starting on the left face (where the pusher starts)
        cands = [(0,)] if ns == 0 else [(0, f) for f in (1, 2, 3)] if ns == 1 else [
            (0, f, g) for f in (1, 3) for g in (0, 2)]  # fmt: skip
        if orders is not None:
            cands = orders[i]
        best = None
        for faces in cands:
            pushes, err = fit_demo(tuple(tgt), faces, params, starts=starts, seed=i, maxfev=maxfev)
            if verbose:
                print(f"demo {i} faces {faces}: error {err * 100:.2f} cm", flush=True)
            if best is None or err < best[1]:
                best = (pushes, err, faces)
        pushes, err, faces = best
        scripts.append(pushes)
        faces_all.append(list(faces) + [-1] * (3 - len(faces)))
        sc = [v for p in pushes for v in (p.offset, p.duration, p.v_t)]
        script_all.append(sc + [math.nan] * (9 - len(sc)))
        errs.append(err)
    lengths = [script_rollout(p, params, horizon=None, fast=True)[1].shape[0] for p in scripts]
    horizon = max(lengths) + REST
    rolls = [script_rollout(p, params, horizon=horizon) for p in scripts]  # the torch model
    x_all, u_all = [r[0].numpy() for r in rolls], [r[1].numpy() for r in rolls]
    return {
        "x": np.stack(x_all),
        "u": np.stack(u_all),
        "dt": np.float64(PUSHING_DT),
        "requested": np.array([t[:3] for t in DEMO_TARGETS], dtype=np.float64),
        "n_switches": np.array([t[3] for t in DEMO_TARGETS], dtype=np.int64),
        "faces": np.array(faces_all, dtype=np.int64),
        "script": np.array(script_all, dtype=np.float64),
        "params": np.array([params.r_s, params.r_p, params.mu_p, params.c], dtype=np.float64),
        "version": np.int64(VERSION),
        "fit_error_m": np.array(errs),
    }




def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m anticipatory.experiments.pushing.demonstrator",
        description=__doc__)
    parser.add_argument("--out", type=Path, default=DEMO_PATH)
    parser.add_argument("--starts", type=int, default=3)
    parser.add_argument("--maxfev", type=int, default=300)
    parser.add_argument("--orders", default=None, help="face order per demo, e.g. '0/0,3/0,3,0' (default: candidates)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    orders = None
    if args.orders:
        orders = [[tuple(int(f) for f in o.split(","))] for o in args.orders.split("/")]
        if len(orders) != len(DEMO_TARGETS):
            raise ValueError(f"--orders needs {len(DEMO_TARGETS)} face orders separated by '/', got {args.orders!r}")
    data = make_demos(starts=args.starts, maxfev=args.maxfev, orders=orders)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(args.out, **data)
    for i in range(len(DEMO_TARGETS)):
        print(f"demo {i}: faces {data['faces'][i]}, final {np.round(data['x'][i, -1, :3], 4)}, "
              f"requested {np.round(data['requested'][i], 4)}")  # fmt: skip
    return data


if __name__ == "__main__":
    main()
