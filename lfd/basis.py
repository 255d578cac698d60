"""Normalised radial basis functions over a phase variable, with time derivatives (Section 6.2.1).

A trajectory of ``T`` steps and ``D`` dimensions is written as ``τ = Φ w`` with
``Φ = Φ¹ᵈ ⊗ I_D`` (Eq. 6.11), ``Φ¹ᵈ[t, m] = φ_m(z_t)`` and phase ``z ∈ [0, 1]``. Positions,
velocities and accelerations are ``q = Φ(t) w``, ``q̇ = Φ̇(t) w``, ``q̈ = Φ̈(t) w`` (Eq. 6.13);
time derivatives follow from phase derivatives through ``dz/dt = 1 / duration``.

Conventions (used by :mod:`anticipatory.lfd.promp` and :mod:`anticipatory.lfd.impedance`):

- weights ``w`` are the row-major flattening of an ``(M, D)`` matrix ``W``: ``w[m*D + d] = W[m, d]``
  (this is what ``Φ¹ᵈ ⊗ I_D`` multiplies), so ``Φ w`` is the row-major flattening of
  ``Φ¹ᵈ W`` of shape ``(T, D)``;
- the RBF centres are evenly spread over ``[0, 1]`` and the squared width ``h`` is given in phase
  units. Section 7.4.1 sets ``h = ((T−1)/N)²`` in *time steps*; for a trajectory sampled at
  ``T`` evenly spaced phases that is ``h_z = h / (T−1)² = 1/N²`` in phase units, the default here
  (:func:`width_from_steps` converts any width given in time steps).
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["RBFBasis", "block_basis", "width_from_steps"]


def width_from_steps(h_steps: float, n_steps: int) -> float:
    """Convert an RBF squared width given in time steps to phase units: ``h_steps / (T−1)²``."""
    if not isinstance(n_steps, int) or n_steps < 2:
        raise ValueError(f"n_steps must be an int >= 2, got {n_steps!r}")
    if not (h_steps > 0 and math.isfinite(h_steps)):
        raise ValueError(f"h_steps must be a positive finite float, got {h_steps!r}")
    return float(h_steps) / float(n_steps - 1) ** 2


def block_basis(phi1d: torch.Tensor, n_dims: int) -> torch.Tensor:
    """``Φ = Φ¹ᵈ ⊗ I_D`` (Eq. 6.11) for every leading index.

    Args:
        phi1d: ``(*B, M)`` basis values at one or more phases.
        n_dims: ``D``.

    Returns:
        ``(*B, D, M*D)`` with ``out[..., d, m*D + d] = phi1d[..., m]``.
    """
    if not isinstance(n_dims, int) or n_dims < 1:
        raise ValueError(f"n_dims must be a positive int, got {n_dims!r}")
    eye = torch.eye(n_dims, dtype=phi1d.dtype, device=phi1d.device)
    # (*B, 1, M, 1) * (D, 1, D) -> (*B, D, M, D) -> (*B, D, M*D)
    out = phi1d[..., None, :, None] * eye[:, None, :]
    return out.reshape(*phi1d.shape[:-1], n_dims, phi1d.shape[-1] * n_dims)


class RBFBasis(nn.Module):
    """``M`` Gaussian RBFs over phase ``z ∈ [0, 1]``, normalised to sum to one (Eq. 6.11).

    ``b_m(z) = exp(−(z − c_m)² / (2h))``, ``φ_m(z) = b_m(z) / Σ_j b_j(z)`` (or ``b_m`` when
    ``normalized=False``), with centres ``c_m`` evenly spread over ``[0, 1]``.

    Args:
        n_basis: ``M`` (≥ 1).
        width: squared width ``h`` in phase units; default ``1/M²`` (Section 7.4.1's
            ``((T−1)/M)²`` time steps, see :func:`width_from_steps`).
        normalized: divide by the sum of the activations (default ``True``).
        duration: duration of the movement in seconds; time derivatives are phase derivatives
            times ``duration⁻¹`` (first) and ``duration⁻²`` (second).
    """

    centers: torch.Tensor

    def __init__(
        self,
        n_basis: int,
        width: float | None = None,
        normalized: bool = True,
        duration: float = 1.0,
    ) -> None:
        super().__init__()
        if not isinstance(n_basis, int) or isinstance(n_basis, bool) or n_basis < 1:
            raise ValueError(f"n_basis must be a positive int, got {n_basis!r}")
        if width is None:
            width = 1.0 / n_basis**2
        if not (isinstance(width, (int, float)) and width > 0 and math.isfinite(width)):
            raise ValueError(f"width must be a positive finite float (phase units), got {width!r}")
        if not (isinstance(duration, (int, float)) and duration > 0 and math.isfinite(duration)):
            raise ValueError(f"duration must be a positive finite float (seconds), got {duration!r}")
        self.n_basis = n_basis
        self.width = float(width)
        self.normalized = bool(normalized)
        self.duration = float(duration)
        self.register_buffer("centers", torch.linspace(0.0, 1.0, n_basis, dtype=torch.float64))

    def extra_repr(self) -> str:
        return (
            f"n_basis={self.n_basis}, width={self.width:.4g}, normalized={self.normalized}, "
            f"duration={self.duration:.4g}"
        )

    def _phase(self, z: torch.Tensor | float) -> torch.Tensor:
        if not isinstance(z, torch.Tensor):
            z = torch.as_tensor(z, dtype=torch.float64, device=self.centers.device)
        if not torch.is_floating_point(z):
            raise TypeError(f"z must be a floating-point tensor, got dtype {z.dtype}")
        if not bool(torch.isfinite(z).all()):
            raise ValueError("z (phase) contains NaN or inf")
        return z

    def forward(self, z: torch.Tensor | float, order: int = 0) -> torch.Tensor:
        """Basis values (``order=0``) or their ``order``-th *time* derivative (1 or 2).

        Args:
            z: phases ``(*B,)`` (a float is a 0-d tensor); values outside ``[0, 1]`` extrapolate.
            order: 0, 1 or 2.

        Returns:
            ``(*B, M)`` in the dtype/device of ``z``.
        """
        if order not in (0, 1, 2):
            raise ValueError(f"order must be 0, 1 or 2, got {order!r}")
        return self.derivatives(z, max_order=order)[order]

    def derivatives(self, z: torch.Tensor | float, max_order: int = 2) -> tuple[torch.Tensor, ...]:
        """``(φ, φ̇, φ̈)`` up to ``max_order`` time derivatives, each ``(*B, M)`` (Eq. 6.13).

        Computed in a numerically stable way from ``r_m = ∂_z log b_m = −(z − c_m)/h``:
        ``φ' = φ (r − E[r])`` and ``φ'' = φ (r² − 1/h − 2 r E[r] − E[r² − 1/h] + 2 E[r]²)`` with
        ``E[x] = Σ_m φ_m x_m`` (the normalised quotient rule), so the softmax never overflows.
        """
        if max_order not in (0, 1, 2):
            raise ValueError(f"max_order must be 0, 1 or 2, got {max_order!r}")
        z = self._phase(z)
        c = self.centers.to(dtype=z.dtype, device=z.device)
        h = self.width
        diff = z[..., None] - c  # (*B, M)
        logb = -0.5 * diff**2 / h
        r = -diff / h  # ∂_z log b_m
        s1 = 1.0 / self.duration
        if not self.normalized:
            b = torch.exp(logb)
            out: list[torch.Tensor] = [b]
            if max_order >= 1:
                out.append(b * r * s1)
            if max_order >= 2:
                out.append(b * (r**2 - 1.0 / h) * s1**2)
            return tuple(out)
        phi = torch.softmax(logb, dim=-1)
        out = [phi]
        if max_order >= 1:
            er = (phi * r).sum(-1, keepdim=True)
            out.append(phi * (r - er) * s1)
        if max_order >= 2:
            r2 = r**2 - 1.0 / h
            er2 = (phi * r2).sum(-1, keepdim=True)
            out.append(phi * (r2 - 2.0 * r * er - er2 + 2.0 * er**2) * s1**2)
        return tuple(out)

    def matrix(
        self,
        n_steps: int,
        order: int = 0,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> torch.Tensor:
        """``Φ¹ᵈ`` (or its time derivative) at ``n_steps`` evenly spaced phases: ``(T, M)``."""
        if not isinstance(n_steps, int) or n_steps < 2:
            raise ValueError(f"n_steps must be an int >= 2, got {n_steps!r}")
        z = torch.linspace(0.0, 1.0, n_steps, dtype=dtype, device=device)
        return self(z, order=order)

    def block(self, z: torch.Tensor | float, n_dims: int, max_order: int = 2) -> tuple[torch.Tensor, ...]:
        """``(Φ, Φ̇, Φ̈)`` blocks ``Φ¹ᵈ(z) ⊗ I_D`` at phases ``z (*B,)``: each ``(*B, D, M*D)``."""
        return tuple(block_basis(p, n_dims) for p in self.derivatives(z, max_order=max_order))
