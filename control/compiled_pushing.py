"""Compiled CPU kernels of the hybrid pusher-slider step (Appendix A, Eq. A.3) and its Jacobians.

A demonstration-guided DDP plan of Section 6.1 rolls the hybrid model out over 640 steps several
times per iteration; in eager torch each explicit-Euler step of :func:`anticipatory.control.dynamics.
pusher_slider_step` is ~60 tiny ops (≈ 1.6 ms per step on this CPU, for one problem or a hundred),
so a rollout costs ≈ 1 s and the forward-mode Jacobians along it ≈ 2–3 s. These kernels run the
same arithmetic as one machine-code loop over the batch (numba, the optional ``fast`` extra):

- :func:`step` — ``x_{t+1} = x_t + dt · g_j(x_t, u_t)`` with the face of :func:`anticipatory.control.dynamics.
  contact_face`, the mode of Table A.1 and the optional projection of a penetrating pusher back on
  its face (``PusherSliderParams.project_contact``), equal to the torch step to round-off (tested).
- :func:`jacobians` — ``A = ∂x_{t+1}/∂x_t`` (7 × 7) and ``B = ∂x_{t+1}/∂u_t`` (7 × 2) with the face,
  the mode, the clamp of the contact coordinate and the projection's case held at the nominal (the
  torch path's convention: "within a mode the derivatives are exact"), by the complex-step
  derivative ``Im f(x + i h e_j) / h`` (Squire & Trapp 1998): every operation in a fixed mode is
  analytic, so the derivative is exact to round-off (no subtraction, ``h = 1e-30``), not a finite
  difference.

:func:`anticipatory.control.dynamics.pusher_slider_step` and
:func:`anticipatory.control.pushing.pusher_slider_jacobians`
dispatch here for float64 CPU tensors outside autograd and ``torch.func`` transforms when numba is
installed (:func:`available`); everything else takes the torch path.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from anticipatory.control.compiled import HAVE_NUMBA, njit

__all__ = ["available", "step", "jacobians", "kernel_args", "step_array", "jacobians_array"]

_STICK, _UP, _DN, _SEP = 0, 1, 2, 3  # anticipatory.control.dynamics.PushMode
_H = 1e-30  # complex step


def available(*tensors: torch.Tensor) -> bool:
    """Whether the compiled kernels can serve these tensors: numba installed, float64 CPU tensors,
    no autograd graph to build, not inside a ``torch.func`` transform (jvp / vmap / grad)."""
    if not HAVE_NUMBA:
        return False
    grad = torch.is_grad_enabled()
    for t in tensors:
        if t.dtype != torch.float64 or t.device.type != "cpu" or (grad and t.requires_grad):
            return False
        if torch._C._functorch.is_functorch_wrapped_tensor(t):
            return False
    return True


@njit(cache=True)
def _face(qx, qy):
    """contact_face: argmax of the penetration depths [-x, -y, x, y] (first on ties)."""
    d = (-qx, -qy, qx, qy)
    best, face = d[0], 0
    for i in range(1, 4):
        if d[i] > best:
            best, face = d[i], i
    return face


@njit(cache=True)
def _frames(face, xf, yf, vx, vy):
    th = face * (math.pi / 2)
    cf, sf = math.cos(th), math.sin(th)
    return cf, sf, cf * xf + sf * yf, -sf * xf + cf * yf, cf * vx + sf * vy, -sf * vx + cf * vy


@njit(cache=True)
def _cone(yc, r_s, mu, c2):
    xc = -r_s
    g_up = (mu * c2 - xc * yc + mu * xc**2) / (c2 + yc**2 - mu * xc * yc)  # Eq. (A.1)
    g_dn = (-mu * c2 - xc * yc - mu * xc**2) / (c2 + yc**2 + mu * xc * yc)  # Eq. (A.2)
    return g_up, g_dn


@njit(cache=True)
def _decide(x, u, dt, r_s, r_p, mu, c, tol, project):
    """Face, mode, clamp side of y_c (−1, 0, +1) and, for the projection, the face and the
    'inside' flag of the stepped state, all from the real nominal."""
    face = _face(x[3], x[4])
    cf, sf, p_x, p_y, v_n, v_t = _frames(face, x[3], x[4], x[5], x[6])
    side = -1 if p_y < -r_s else (1 if p_y > r_s else 0)
    yc = min(max(p_y, -r_s), r_s)
    g_up, g_dn = _cone(yc, r_s, mu, c * c)
    touching = (-p_x <= r_s + r_p + tol) and (abs(p_y) <= r_s)
    contact = touching and v_n > 0
    up = v_t > g_up * v_n
    dn = v_t < g_dn * v_n
    mode = _SEP
    if contact and not up and not dn:
        mode = _STICK
    if contact and up:
        mode = _UP
    if contact and dn:
        mode = _DN
    face1, inside1 = 0, False
    if project:
        x1 = np.empty(7)
        _eval(x, u, dt, r_s, mu, c, face, mode, side, False, 0, False, x1)
        face1 = _face(x1[3], x1[4])
        _, _, p1x, p1y, _, _ = _frames(face1, x1[3], x1[4], x1[5], x1[6])
        inside1 = (p1x > -(r_s + r_p)) and (abs(p1y) <= r_s)
    return face, mode, side, face1, inside1


@njit(cache=True)
def _eval(x, u, dt, r_s, mu, c, face, mode, side, project, face1, inside1, out, r_p=0.0):
    """One Euler step in a fixed face / mode / clamp / projection case (real or complex ``x, u``)."""
    cf, sf, p_x, p_y, v_n, v_t = _frames(face, x[3], x[4], x[5], x[6])
    c2, xc = c * c, -r_s
    yc = p_y if side == 0 else side * r_s + 0.0 * p_y
    g_up, g_dn = _cone(yc, r_s, mu, c2)
    zero = 0.0 * v_n
    if mode == _SEP:
        w_n, w_t = zero, zero
    elif mode == _STICK:
        w_n, w_t = v_n, v_t
    elif mode == _UP:
        w_n, w_t = v_n, g_up * v_n
    else:
        w_n, w_t = v_n, g_dn * v_n
    den = c2 + xc**2 + yc**2
    vs_n = ((c2 + xc**2) * w_n + xc * yc * w_t) / den  # Q w
    vs_t = (xc * yc * w_n + (c2 + yc**2) * w_t) / den
    om = (-yc * w_n + xc * w_t) / den
    pd_n, pd_t = v_n - w_n, v_t - w_t
    wx, wy = cf * vs_n - sf * vs_t, sf * vs_n + cf * vs_t
    cth, sth = np.cos(x[2]), np.sin(x[2])
    out[0] = x[0] + dt * (cth * wx - sth * wy)
    out[1] = x[1] + dt * (sth * wx + cth * wy)
    out[2] = x[2] + dt * om
    out[3] = x[3] + dt * (cf * pd_n - sf * pd_t)
    out[4] = x[4] + dt * (sf * pd_n + cf * pd_t)
    out[5] = x[5] + dt * u[0]
    out[6] = x[6] + dt * u[1]
    if project:
        cf1, sf1, q_x, q_y, _, _ = _frames(face1, out[3], out[4], out[5], out[6])
        if inside1:
            q_x = -(r_s + r_p) + 0.0 * q_x
        out[3], out[4] = cf1 * q_x - sf1 * q_y, sf1 * q_x + cf1 * q_y


@njit(cache=True)
def _step_kernel(x, u, dt, r_s, r_p, mu, c, tol, project, out):
    for i in range(x.shape[0]):
        face, mode, side, face1, inside1 = _decide(x[i], u[i], dt, r_s, r_p, mu, c, tol, project)
        _eval(x[i], u[i], dt, r_s, mu, c, face, mode, side, project, face1, inside1, out[i], r_p)


@njit(cache=True)
def _jac_kernel(x, u, dt, r_s, r_p, mu, c, tol, project, A, B):
    xz = np.empty(7, dtype=np.complex128)
    uz = np.empty(2, dtype=np.complex128)
    oz = np.empty(7, dtype=np.complex128)
    for i in range(x.shape[0]):
        face, mode, side, face1, inside1 = _decide(x[i], u[i], dt, r_s, r_p, mu, c, tol, project)
        for j in range(9):
            for a in range(7):
                xz[a] = x[i, a]
            for a in range(2):
                uz[a] = u[i, a]
            if j < 7:
                xz[j] += 1j * _H
            else:
                uz[j - 7] += 1j * _H
            _eval(xz, uz, dt, r_s, mu, c, face, mode, side, project, face1, inside1, oz, r_p)
            for a in range(7):
                d = oz[a].imag / _H
                if j < 7:
                    A[i, a, j] = d
                else:
                    B[i, a, j - 7] = d


def _flat(x: torch.Tensor, u: torch.Tensor):
    if x.shape[:-1] == u.shape[:-1]:  # the common case (torch.broadcast_shapes costs ~90 µs a call)
        lead = x.shape[:-1]
        return lead, np.ascontiguousarray(x.reshape(-1, 7).numpy()), np.ascontiguousarray(u.reshape(-1, 2).numpy())
    lead = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    xf = np.ascontiguousarray(x.expand(*lead, 7).reshape(-1, 7).numpy())
    uf = np.ascontiguousarray(u.expand(*lead, 2).reshape(-1, 2).numpy())
    return lead, xf, uf


def _args(params, dt):
    return (float(dt), float(params.r_s), float(params.r_p), float(params.mu_p), float(params.c),
            float(params.contact_tol), bool(params.project_contact))  # fmt: skip


def step(x: torch.Tensor, u: torch.Tensor, dt: float, params) -> torch.Tensor:
    """Compiled :func:`anticipatory.control.dynamics.pusher_slider_step`: ``x (..., 7)``, ``u (..., 2)`` float64
    CPU → ``(..., 7)`` (broadcast batch shapes)."""
    lead, xf, uf = _flat(x, u)
    out = np.empty_like(xf)
    _step_kernel(xf, uf, *_args(params, dt), out)
    return torch.from_numpy(out).reshape(*lead, 7)


def jacobians(x: torch.Tensor, u: torch.Tensor, dt: float, params) -> tuple[torch.Tensor, torch.Tensor]:
    """Compiled :func:`anticipatory.control.pushing.pusher_slider_jacobians`: ``A (..., 7, 7)``, ``B (..., 7, 2)``
    of the step at ``x (..., 7)``, ``u (..., 2)`` (face, mode and projection case held fixed)."""
    lead, xf, uf = _flat(x, u)
    A = np.empty((xf.shape[0], 7, 7))
    B = np.empty((xf.shape[0], 7, 2))
    _jac_kernel(xf, uf, *_args(params, dt), A, B)
    return torch.from_numpy(A).reshape(*lead, 7, 7), torch.from_numpy(B).reshape(*lead, 7, 2)


def kernel_args(params, dt: float) -> tuple:
    """The scalar arguments of the kernels for ``params`` and ``dt`` (compute once per model)."""
    return _args(params, dt)


def step_array(x: np.ndarray, u: np.ndarray, dt: float, params, args: tuple | None = None,
               out: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """:func:`step` on C-contiguous float64 numpy arrays ``x (N, 7)``, ``u (N, 2)`` → ``(N, 7)``, no
    torch round trip (for per-node callers such as a Crocoddyl action model: pass ``args =
    kernel_args(params, dt)`` and an ``out`` buffer to skip the per-call conversions)."""
    out = np.empty((x.shape[0], 7)) if out is None else out
    _step_kernel(x, u, *(args or _args(params, dt)), out)
    return out


def jacobians_array(
    x: np.ndarray, u: np.ndarray, dt: float, params, args: tuple | None = None,
    A: np.ndarray | None = None, B: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """:func:`jacobians` on C-contiguous float64 numpy arrays: ``A (N, 7, 7)``, ``B (N, 7, 2)``."""
    A = np.empty((x.shape[0], 7, 7)) if A is None else A
    B = np.empty((x.shape[0], 7, 2)) if B is None else B
    _jac_kernel(x, u, *(args or _args(params, dt)), A, B)
    return A, B
