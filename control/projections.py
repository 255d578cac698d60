"""Euclidean projections onto the geometric sets of Chapter 3 (Table 3.1, Eq. 3.13, Section 3.4).

Every set is an object implementing the :class:`Projection` protocol:

``project(z) -> Tensor``
    The Euclidean projection Π_C(z) = argmin_{x ∈ C} ‖x − z‖₂ (Eq. 3.1), applied to the last
    dimension of ``z`` with shape ``(*B, D)``; the result has the same shape, dtype and device.
    Projections are written with differentiable torch ops, so autograd flows through them (they
    are differentiable everywhere except on the kinks of the set, e.g. its boundary).
``contains(z, atol=1e-8) -> BoolTensor``
    Membership test with tolerance ``atol``, shape ``(*B,)``.
``dim``
    The size ``D`` of the last dimension the set acts on, or ``None`` when any size is accepted.

Set parameters are tensors that broadcast against ``z``'s leading dimensions, so one object can
hold a different set per problem of a batch (e.g. a ``(B, D)`` centre for ``(B, D)`` points).

Sets (Table 3.1 unless noted):

- :class:`Bounds` — ``l ≤ x ≤ u`` (component-wise clipping; ``±inf`` allowed).
- :class:`AffineSlab` — ``l ≤ aᵀx ≤ u`` (hyperplane when ``l = u``, half-space when one is inf).
- :class:`QuadricShell` — ``l ≤ ½‖x − c‖² ≤ u``: inside a ball (``l = 0``), outside a ball
  (``u = inf``, nonconvex) or an annulus; constructors :meth:`QuadricShell.ball`,
  :meth:`QuadricShell.outside_ball`, :meth:`QuadricShell.annulus`.
- :class:`SecondOrderCone` — ``‖x‖ ≤ t`` with ``z = (x, t)`` (Appendix A.2.6).
- :class:`ZeroSet` — ``{0}``: equality constraints ``h(x) = 0`` (Section 3.3.2).
- :class:`BoxInside` / :class:`BoxOutside` — ``|x_i − c_i| ≤ w_i ∀i`` (infinity-norm ball) and its
  closed complement ``∃i: |x_i − c_i| ≥ w_i`` (Eq. 3.13, nonconvex).
- :class:`PolytopeInside` / :class:`PolytopeOutside` — ``Ax ≤ b`` (Dykstra's alternating
  projections, Section 3.1 [64]; inside ALSPG prefer one constraint ``g(x) = Ax`` in
  ``Bounds(upper=b)``, i.e. the sum of half-space terms of Section 3.4.1) and ``∃i: a_iᵀx ≥ b_i``
  (nearest face, Section 3.4.1, nonconvex).
- :class:`LinearTransform` — Π_C'(x) = A⁻¹ Π_C(A(x − x_c)) + x_c with ``A = diag(s) Qᵀ``
  (Section 3.4.2); :func:`rectangle` builds rotated, scaled rectangles inside/outside.

Bad parameters (``l > u``, NaN, wrong shapes, non-orthogonal rotations) raise ``ValueError``; a
non-tensor point raises ``TypeError``; a point whose last dimension does not match ``dim`` raises
``ValueError``.
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

__all__ = [
    "Projection",
    "Bounds",
    "AffineSlab",
    "QuadricShell",
    "SecondOrderCone",
    "ZeroSet",
    "BoxInside",
    "BoxOutside",
    "PolytopeInside",
    "PolytopeOutside",
    "LinearTransform",
    "rectangle",
    "rotation_2d",
]


@runtime_checkable
class Projection(Protocol):
    """A closed set with an (easy) Euclidean projection; see the module docstring."""

    @property
    def dim(self) -> int | None: ...

    def project(self, z: Tensor) -> Tensor: ...

    def contains(self, z: Tensor, atol: float = 1e-8) -> Tensor: ...


# ----------------------------------------------------------------------------- helpers


def _as_param(value: Tensor | float, name: str) -> Tensor:
    """Convert a set parameter to a float64 tensor (cast to z's dtype/device at projection time)."""
    if isinstance(value, Tensor):
        t = value.detach().clone().to(torch.float64)
    elif isinstance(value, (int, float)):
        t = torch.tensor(float(value), dtype=torch.float64)
    else:
        try:
            t = torch.as_tensor(value, dtype=torch.float64)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"{name} must be a tensor or a float, got {type(value).__name__}") from exc
    if torch.isnan(t).any():
        raise ValueError(f"{name} must not contain NaN")
    return t


def _finite(t: Tensor, name: str) -> Tensor:
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite")
    return t


def _check_point(z: Tensor, dim: int | None, name: str = "z") -> None:
    if not isinstance(z, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(z).__name__}")
    if not z.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {z.dtype}")
    if z.ndim < 1:
        raise ValueError(f"{name} must have shape (*B, D), got a 0-d tensor")
    if dim is not None and z.shape[-1] != dim:
        raise ValueError(f"{name} must have last dimension {dim}, got shape {tuple(z.shape)}")


def _vec_dim(t: Tensor) -> int | None:
    return int(t.shape[-1]) if t.ndim >= 1 else None


def _p(t: Tensor, z: Tensor) -> Tensor:
    return t.to(dtype=z.dtype, device=z.device)


def rotation_2d(angle: float | Tensor, dtype: torch.dtype = torch.float64) -> Tensor:
    """2D rotation matrix ``R(θ)``, shape ``(*θ.shape, 2, 2)``."""
    a = torch.as_tensor(angle, dtype=dtype)
    c, s = torch.cos(a), torch.sin(a)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


# ----------------------------------------------------------------------------- Table 3.1


class Bounds:
    """Bounded domain ``l ≤ x ≤ u`` (Table 3.1, column 1): Π(x) = min(max(x, l), u).

    Args:
        lower, upper: tensors broadcastable to the points ``(*B, D)`` (or floats); ``±inf`` allowed.
            ``None`` means unbounded on that side.
    """

    separable = True

    def __init__(self, lower: Tensor | float | None = None, upper: Tensor | float | None = None) -> None:
        lo = _as_param(-math.inf if lower is None else lower, "lower")
        up = _as_param(math.inf if upper is None else upper, "upper")
        try:
            torch.broadcast_shapes(lo.shape, up.shape)
        except RuntimeError as exc:
            raise ValueError(f"lower {tuple(lo.shape)} and upper {tuple(up.shape)} do not broadcast") from exc
        if (lo > up).any():
            raise ValueError("Bounds: lower must be <= upper component-wise")
        self.lower, self.upper = lo, up

    @property
    def dim(self) -> int | None:
        return _vec_dim(self.lower) or _vec_dim(self.upper)

    def project(self, z: Tensor) -> Tensor:
        _check_point(z, self.dim)
        return torch.minimum(torch.maximum(z, _p(self.lower, z)), _p(self.upper, z))

    def contains(self, z: Tensor, atol: float = 1e-8) -> Tensor:
        _check_point(z, self.dim)
        return ((z >= _p(self.lower, z) - atol) & (z <= _p(self.upper, z) + atol)).all(-1)


class AffineSlab:
    """Affine slab ``l ≤ aᵀx ≤ u`` (Table 3.1, column 2; Appendix A.2.6 "affine projections").

    Π(x) = x − a (aᵀx − u)/‖a‖² if aᵀx > u, x − a (aᵀx − l)/‖a‖² if aᵀx < l, else x.
    ``l = u`` gives the hyperplane of Fig. 3.1b, one infinite side a half-space.

    Args:
        a: normal, shape ``(*B, D)`` (nonzero); lower, upper: shape ``(*B,)`` or floats.
    """

    separable = False

    def __init__(self, a: Tensor, lower: Tensor | float | None = None, upper: Tensor | float | None = None):
        a = _finite(_as_param(a, "a"), "a")
        if a.ndim < 1:
            raise ValueError("a must have shape (*B, D)")
        if (a.norm(dim=-1) == 0).any():
            raise ValueError("a must be nonzero")
        lo = _as_param(-math.inf if lower is None else lower, "lower")
        up = _as_param(math.inf if upper is None else upper, "upper")
        if (lo > up).any():
            raise ValueError("AffineSlab: lower must be <= upper")
        self.a, self.lower, self.upper = a, lo, up

    @property
    def dim(self) -> int:
        return int(self.a.shape[-1])

    def project(self, z: Tensor) -> Tensor:
        _check_point(z, self.dim)
        a = _p(self.a, z)
        az = (a * z).sum(-1)  # (*B,)
        target = torch.minimum(torch.maximum(az, _p(self.lower, z)), _p(self.upper, z))
        # target - aᵀz is zero inside; otherwise it reproduces both cases of Table 3.1
        return z + a * ((target - az) / (a * a).sum(-1)).unsqueeze(-1)

    def contains(self, z: Tensor, atol: float = 1e-8) -> Tensor:
        _check_point(z, self.dim)
        a = _p(self.a, z)
        az = (a * z).sum(-1)
        return (az >= _p(self.lower, z) - atol) & (az <= _p(self.upper, z) + atol)


class QuadricShell:
    """Quadric shell ``l ≤ ½‖x − c‖² ≤ u`` (Table 3.1, column 3; Appendix A.2.6).

    Π(x) = c + (x − c)√(2u)/‖x − c‖ above, c + (x − c)√(2l)/‖x − c‖ below, else x. With ``l = 0``
    it is the (convex) ball of radius √(2u); with ``u = inf`` the (nonconvex) outside of the ball of
    radius √(2l); both finite: an annulus (Fig. 3.1c). At ``x = c`` with ``l > 0`` every point of
    the inner sphere is a nearest point; we return ``c + √(2l) e₁``.

    Args:
        lower, upper: ``0 ≤ l ≤ u`` of shape ``(*B,)`` or floats; center: ``(*B, D)`` or None (origin).
    """

    separable = False

    def __init__(
        self,
        lower: Tensor | float = 0.0,
        upper: Tensor | float = math.inf,
        center: Tensor | None = None,
    ) -> None:
        lo, up = _as_param(lower, "lower"), _as_param(upper, "upper")
        if (lo < 0).any():
            raise ValueError("QuadricShell: lower must be >= 0 (½‖x‖² is nonnegative)")
        if (lo > up).any():
            raise ValueError("QuadricShell: lower must be <= upper")
        if torch.isinf(lo).any():
            raise ValueError("QuadricShell: lower must be finite")
        self.lower, self.upper = lo, up
        self.center = None if center is None else _finite(_as_param(center, "center"), "center")

    @classmethod
    def ball(cls, radius: Tensor | float, center: Tensor | None = None) -> QuadricShell:
        """Closed ball ``‖x − c‖ ≤ r``."""
        r = _as_param(radius, "radius")
        if (r < 0).any():
            raise ValueError("radius must be >= 0")
        return cls(0.0, 0.5 * r**2, center)

    @classmethod
    def outside_ball(cls, radius: Tensor | float, center: Tensor | None = None) -> QuadricShell:
        """Closed outside of the ball, ``‖x − c‖ ≥ r`` (nonconvex)."""
        r = _as_param(radius, "radius")
        if (r < 0).any():
            raise ValueError("radius must be >= 0")
        return cls(0.5 * r**2, math.inf, center)

    @classmethod
    def annulus(
        cls, r_in: Tensor | float, r_out: Tensor | float, center: Tensor | None = None
    ) -> QuadricShell:
        """``r_in ≤ ‖x − c‖ ≤ r_out`` (Fig. 3.1c)."""
        ri, ro = _as_param(r_in, "r_in"), _as_param(r_out, "r_out")
        if (ri < 0).any() or (ri > ro).any():
            raise ValueError("annulus needs 0 <= r_in <= r_out")
        return cls(0.5 * ri**2, 0.5 * ro**2, center)

    @property
    def dim(self) -> int | None:
        return None if self.center is None else _vec_dim(self.center)

    def project(self, z: Tensor) -> Tensor:
        _check_point(z, self.dim)
        c = torch.zeros((), dtype=z.dtype, device=z.device) if self.center is None else _p(self.center, z)
        y = z - c
        r = y.norm(dim=-1, keepdim=True)  # (*B, 1)
        r_lo = torch.sqrt(2 * _p(self.lower, z)).unsqueeze(-1)
        r_up = torch.sqrt(2 * _p(self.upper, z)).unsqueeze(-1)
        e1 = torch.zeros_like(y)
        e1[..., 0] = 1.0
        zero = r == 0
        safe_r = torch.where(zero, torch.ones_like(r), r)
        direction = torch.where(zero, e1, y / safe_r)
        r_new = torch.minimum(torch.maximum(r, r_lo), r_up)
        changed = (r > r_up) | (r < r_lo)
        return c + torch.where(changed, direction * r_new, y)

    def contains(self, z: Tensor, atol: float = 1e-8) -> Tensor:
        _check_point(z, self.dim)
        c = 0.0 if self.center is None else _p(self.center, z)
        r = (z - c).norm(dim=-1)
        lo, up = torch.sqrt(2 * _p(self.lower, z)), torch.sqrt(2 * _p(self.upper, z))
        return (r >= lo - atol) & (r <= up + atol)


class SecondOrderCone:
    """Unit second-order cone ``{(x, t) : ‖x‖₂ ≤ t}`` (Table 3.1, column 4; Appendix A.2.6).

    The point is ``z = (x, t)`` of shape ``(*B, n + 1)``: the cone variable ``t`` is the last entry.
    Π(x, t) = (x, t) if ‖x‖ ≤ t; (0, 0) if ‖x‖ ≤ −t; ((‖x‖ + t)/2)(x/‖x‖, 1) otherwise.
    """

    separable = False

    @property
    def dim(self) -> int | None:
        return None

    def project(self, z: Tensor) -> Tensor:
        _check_point(z, None)
        if z.shape[-1] < 2:
            raise ValueError(f"z must have shape (*B, n+1) with n >= 1, got {tuple(z.shape)}")
        x, t = z[..., :-1], z[..., -1:]
        nx = x.norm(dim=-1, keepdim=True)
        safe = torch.where(nx > 0, nx, torch.ones_like(nx))
        scale = 0.5 * (nx + t)
        boundary = torch.cat([scale * x / safe, scale], -1)
        inside = nx <= t
        polar = nx <= -t
        return torch.where(inside, z, torch.where(polar, torch.zeros_like(z), boundary))

    def contains(self, z: Tensor, atol: float = 1e-8) -> Tensor:
        _check_point(z, None)
        return z[..., :-1].norm(dim=-1) <= z[..., -1] + atol


class ZeroSet:
    """The set ``{0}``: an equality constraint h(x) = 0 as a projection, Π(h) = 0 (Section 3.3.2)."""

    separable = True

    @property
    def dim(self) -> int | None:
        return None

    def project(self, z: Tensor) -> Tensor:
        _check_point(z, None)
        return torch.zeros_like(z)

    def contains(self, z: Tensor, atol: float = 1e-8) -> Tensor:
        _check_point(z, None)
        return z.abs().amax(-1) <= atol


# ----------------------------------------------------------------------------- boxes (Eq. 3.13)


class _BoxBase:
    def __init__(self, half_width: Tensor | float, center: Tensor | None = None) -> None:
        w = _finite(_as_param(half_width, "half_width"), "half_width")
        if (w < 0).any():
            raise ValueError("half_width must be >= 0")
        self.half_width = w
        self.center = None if center is None else _finite(_as_param(center, "center"), "center")
        if self.center is not None and w.ndim >= 1:
            try:
                torch.broadcast_shapes(w.shape, self.center.shape)
            except RuntimeError as exc:
                raise ValueError(
                    f"half_width {tuple(w.shape)} and center {tuple(self.center.shape)} do not broadcast"
                ) from exc

    @property
    def dim(self) -> int | None:
        return _vec_dim(self.half_width) or (None if self.center is None else _vec_dim(self.center))

    def _local(self, z: Tensor) -> tuple[Tensor, Tensor | float]:
        _check_point(z, self.dim)
        c = 0.0 if self.center is None else _p(self.center, z)
        return z - c, c


class BoxInside(_BoxBase):
    """Inside of an axis-aligned box ``|x_i − c_i| ≤ w_i`` (the infinity-norm ball ‖x − c‖_∞ ≤ u of
    Section 3.4.1 when all ``w_i = u``): a clipping operation.

    Args:
        half_width: ``(*B, D)`` or a float (square); center: ``(*B, D)`` or None.
    """

    separable = True

    def project(self, z: Tensor) -> Tensor:
        y, c = self._local(z)
        w = _p(self.half_width, z)
        return c + torch.minimum(torch.maximum(y, -w), w)

    def contains(self, z: Tensor, atol: float = 1e-8) -> Tensor:
        y, _ = self._local(z)
        return (y.abs() <= _p(self.half_width, z) + atol).all(-1)


class BoxOutside(_BoxBase):
    """Closed outside of an axis-aligned box, ``∃i: |x_i − c_i| ≥ w_i`` (Eq. 3.13, nonconvex).

    Eq. (3.13) is typeset as "x₀ⱼ if x₀ₖ ≤ l"; the mathematically correct statement, which we
    implement, is: a point already outside (``|y_k| ≥ l`` for k = argmaxᵢ |yᵢ|) is returned
    unchanged, otherwise only coordinate k moves, to ``l·sign(y_k)``. For a rectangle with
    different half-widths the nearest face is k = argminᵢ (wᵢ − |yᵢ|), which reduces to
    argmaxᵢ |yᵢ| for the square of the thesis. ``sign(0)`` is taken as +1.
    """

    separable = False

    def project(self, z: Tensor) -> Tensor:
        y, c = self._local(z)
        w = _p(self.half_width, z).expand_as(y)
        gap = w - y.abs()  # distance to each pair of faces (*B, D)
        outside = (gap <= 0).any(-1, keepdim=True)
        k = gap.argmin(-1, keepdim=True)  # nearest face
        sign = torch.where(y.gather(-1, k) >= 0, 1.0, -1.0).to(y)
        moved = y.scatter(-1, k, sign * w.gather(-1, k))
        return c + torch.where(outside, y, moved)

    def contains(self, z: Tensor, atol: float = 1e-8) -> Tensor:
        y, _ = self._local(z)
        return (y.abs() >= _p(self.half_width, z) - atol).any(-1)


# ----------------------------------------------------------------------------- polytopes (3.4.1)


class _PolytopeBase:
    def __init__(self, A: Tensor, b: Tensor) -> None:
        A = _finite(_as_param(A, "A"), "A")
        b = _finite(_as_param(b, "b"), "b")
        if A.ndim < 2:
            raise ValueError(f"A must have shape (*B, m, D), got {tuple(A.shape)}")
        if b.ndim < 1 or b.shape[-1] != A.shape[-2]:
            raise ValueError(f"b must have shape (*B, m) with m = {A.shape[-2]}, got {tuple(b.shape)}")
        if (A.norm(dim=-1) == 0).any():
            raise ValueError("every row of A must be nonzero")
        self.A, self.b = A, b

    @property
    def dim(self) -> int:
        return int(self.A.shape[-1])

    def _residual(self, z: Tensor) -> Tensor:
        """``b − A z``, shape ``(*B, m)``."""
        _check_point(z, self.dim)
        A = _p(self.A, z)
        return _p(self.b, z) - (A @ z.unsqueeze(-1)).squeeze(-1)


class PolytopeInside(_PolytopeBase):
    """Convex polytope ``{x : Ax ≤ b}`` (Section 3.4.1).

    Inside ALSPG the thesis handles it as the sum of its half-space projections: use the single
    constraint ``g(x) = A x`` with ``Bounds(upper=b)`` (the augmented Lagrangian term then is the sum
    of the m half-space terms). As a stand-alone projection, :meth:`project` runs Dykstra's
    alternating projection algorithm (Section 3.1, [64]) over the half-spaces, which converges to the
    exact Euclidean projection; ``max_iter`` and ``tol`` control it.

    Args:
        A: ``(*B, m, D)``; b: ``(*B, m)``.
    """

    separable = False

    def __init__(self, A: Tensor, b: Tensor, max_iter: int = 5000, tol: float = 1e-12) -> None:
        super().__init__(A, b)
        self.max_iter, self.tol = int(max_iter), float(tol)

    def project(self, z: Tensor) -> Tensor:
        _check_point(z, self.dim)
        A = _p(self.A, z)  # (*B, m, D)
        b = _p(self.b, z)  # (*B, m)
        m, D = A.shape[-2], A.shape[-1]
        batch = torch.broadcast_shapes(z.shape[:-1], A.shape[:-2], b.shape[:-1])
        x = z.expand(*batch, D).clone()
        incr = [torch.zeros_like(x) for _ in range(m)]  # Dykstra's correction per half-space
        for _ in range(self.max_iter):
            x_prev = x
            for i in range(m):
                ai = A[..., i, :]
                v = x + incr[i]
                viol = ((ai * v).sum(-1) - b[..., i]).clamp_min(0)
                x = v - ai * (viol / (ai * ai).sum(-1)).unsqueeze(-1)
                incr[i] = v - x
            if (x - x_prev).abs().max() <= self.tol:
                break
        return x

    def contains(self, z: Tensor, atol: float = 1e-8) -> Tensor:
        return (self._residual(z) >= -atol).all(-1)


class PolytopeOutside(_PolytopeBase):
    """Closed outside of a convex polytope, ``{x : ∃i, a_iᵀx ≥ b_i}`` (Section 3.4.1, nonconvex).

    A point inside is moved to the nearest face: i* = argminᵢ (bᵢ − aᵢᵀx)/‖aᵢ‖ (its distance to the
    hyperplane i), then projected onto the half-space aᵢ*ᵀx ≥ bᵢ* (Table 3.1). Points already outside
    are returned unchanged.

    Args:
        A: ``(*B, m, D)``; b: ``(*B, m)``.
    """

    separable = False

    def project(self, z: Tensor) -> Tensor:
        res = self._residual(z)  # (*B, m)
        A = _p(self.A, z)
        norms = A.norm(dim=-1)  # (*B, m)
        outside = (res <= 0).any(-1, keepdim=True)
        i = (res / norms).argmin(-1, keepdim=True)  # (*B, 1)
        A_b = A.expand(*res.shape, A.shape[-1])
        ai = A_b.gather(-2, i.unsqueeze(-1).expand(*i.shape[:-1], 1, A.shape[-1])).squeeze(-2)  # (*B, D)
        step = (res.gather(-1, i) / (ai * ai).sum(-1, keepdim=True)) * ai
        return torch.where(outside, z, z + step)

    def contains(self, z: Tensor, atol: float = 1e-8) -> Tensor:
        return (self._residual(z) <= atol).any(-1)


# ----------------------------------------------------------------------------- transforms (3.4.2)


class LinearTransform:
    """The set C' = {x : A(x − x_c) ∈ C} with Π_C'(x) = A⁻¹ Π_C(A(x − x_c)) + x_c (Section 3.4.2).

    ``A = diag(scale) Qᵀ`` with ``Q`` orthogonal (``rotation``) and ``scale > 0``: a point is first
    rotated into the set's frame, then scaled per axis. The formula is the exact Euclidean
    projection when A is orthogonal times a *uniform* scale (a similarity, for any set), and also with
    a non-uniform scale when the base set is separable per coordinate (bounds, inside of a box, zero
    set), because clipping commutes with per-axis scaling. The thesis writes ``A = R(θ)D``; we use
    the order ``D Rᵀ`` (rotate, then scale), the one for which the set is a rotated rectangle and the
    projection is exact. For a nonseparable base (outside of a box, balls) a non-uniform scale would
    give a feasible but not the nearest point, so it is refused (``ValueError``): give such sets
    per-axis sizes instead (see :func:`rectangle`).

    Args:
        base: the set C (any :class:`Projection`); rotation: ``(D, D)`` orthogonal or None (identity);
        scale: ``(D,)`` positive or a float or None (ones); center: ``(*B, D)`` or None (origin).
    """

    def __init__(
        self,
        base: Projection,
        rotation: Tensor | None = None,
        scale: Tensor | float | None = None,
        center: Tensor | None = None,
    ) -> None:
        if not isinstance(base, Projection):
            raise TypeError("base must implement the Projection protocol (project, contains, dim)")
        self.base = base
        self.rotation = None if rotation is None else _finite(_as_param(rotation, "rotation"), "rotation")
        if self.rotation is not None:
            Q = self.rotation
            if Q.ndim != 2 or Q.shape[0] != Q.shape[1]:
                raise ValueError(f"rotation must be a square (D, D) matrix, got {tuple(Q.shape)}")
            if not torch.allclose(Q.T @ Q, torch.eye(Q.shape[0], dtype=Q.dtype), atol=1e-8):
                raise ValueError("rotation must be orthogonal (QᵀQ = I)")
        self.scale = None if scale is None else _finite(_as_param(scale, "scale"), "scale")
        if self.scale is not None:
            if (self.scale <= 0).any():
                raise ValueError("scale must be > 0")
            if self.scale.ndim > 1:
                raise ValueError("scale must be a float or a (D,) vector")
            uniform = bool((self.scale == self.scale.reshape(-1)[0]).all())
            if not uniform and not getattr(base, "separable", False):
                raise ValueError(
                    "a non-uniform scale is exact only for separable base sets; "
                    f"{type(base).__name__} is not "
                    "(give it per-axis sizes instead, e.g. BoxOutside(half_width=...))"
                )
        self.center = None if center is None else _finite(_as_param(center, "center"), "center")
        dims = {
            d
            for d in (
                self._dim(self.rotation, 0),
                _vec_dim(self.scale) if self.scale is not None else None,
                _vec_dim(self.center) if self.center is not None else None,
                base.dim,
            )
            if d
        }
        if len(dims) > 1:
            raise ValueError(f"inconsistent dimensions among rotation/scale/center/base: {sorted(dims)}")
        self._d = dims.pop() if dims else None

    @staticmethod
    def _dim(t: Tensor | None, axis: int) -> int | None:
        return None if t is None else int(t.shape[axis])

    @property
    def dim(self) -> int | None:
        return self._d

    def _to_local(self, z: Tensor) -> Tensor:
        y = z if self.center is None else z - _p(self.center, z)
        if self.rotation is not None:
            y = y @ _p(self.rotation, z)  # Qᵀ y for row vectors, (*B, D)
        if self.scale is not None:
            y = y * _p(self.scale, z)
        return y

    def _to_global(self, y: Tensor, z: Tensor) -> Tensor:
        if self.scale is not None:
            y = y / _p(self.scale, z)
        if self.rotation is not None:
            y = y @ _p(self.rotation, z).T  # Q y
        return y if self.center is None else y + _p(self.center, z)

    def project(self, z: Tensor) -> Tensor:
        _check_point(z, self.dim)
        return self._to_global(self.base.project(self._to_local(z)), z)

    def contains(self, z: Tensor, atol: float = 1e-8) -> Tensor:
        _check_point(z, self.dim)
        # atol is measured in the base frame; scale it so that it stays a Euclidean tolerance
        s = 1.0 if self.scale is None else float(self.scale.max())
        return self.base.contains(self._to_local(z), atol * s)


def rectangle(
    center: Tensor,
    half_lengths: Tensor,
    angle: float | Tensor = 0.0,
    inside: bool = True,
) -> LinearTransform:
    """A 2D rectangle rotated by ``angle`` (Section 3.4.2, Fig. 3.5), inside or (closed) outside.

    Built as the orthogonal transform (exact, Section 3.4.2) of an axis-aligned box with per-axis
    half-lengths: the scaling of the thesis's ``A = R(θ)D`` is absorbed into the box's half-widths,
    which keeps the outside projection exact (nearest face).

    Args:
        center: ``(2,)``; half_lengths: ``(2,)`` positive; angle: rotation in radians.
    """
    c = _finite(_as_param(center, "center"), "center")
    h = _finite(_as_param(half_lengths, "half_lengths"), "half_lengths")
    if c.shape != (2,) or h.shape != (2,):
        raise ValueError(
            f"center and half_lengths must have shape (2,), got {tuple(c.shape)}, {tuple(h.shape)}"
        )
    base = BoxInside(h) if inside else BoxOutside(h)
    return LinearTransform(base, rotation=rotation_2d(angle, dtype=c.dtype), center=c)
