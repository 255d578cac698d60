"""One feedback law with memory and its closed-loop rollout (thesis Section 4.2, Eqs. 4.2-4.9).

The SLS controllers (eSLS, Algorithm 4; iSLS, Algorithm 5; the nullspace SLS of Section 5.4) are
time-varying affine laws with memory, written on the stacked trajectories of Section 4.2
(``x = [x_0; ...; x_{N-1}]``, ``u = [u_0; ...; u_{N-1}]``)::

    u_t = û_t + Σ_{s ≤ t} K_{t,s} (x_s − x̂_s) + k_t,

with ``K (N nu, N nx)`` lower block triangular (the block ``K_{t,s}`` acts on ``x_s``), ``k (N nu)``
and the nominal trajectory ``(x̂, û)`` (zero for the linear-system controllers, whose ``k`` then
holds the whole feedforward ``(I − K Su) d_u``; the iSLS nominal for nonlinear systems).
:class:`FeedbackLaw` holds these and owns the closed loop:

- :meth:`FeedbackLaw.rollout` on linear dynamics ``x_{t+1} = A_t x_t + B_t u_t + w_t``;
- :meth:`FeedbackLaw.rollout_nonlinear` on ``x_{t+1} = f(x_t, u_t) + w_t``;
- both take an optional ``project(t, x_{t+1}) -> x_{t+1}`` applied after every step (a state
  constraint enforced by the world, e.g. an obstacle pushing an agent back: the change it makes
  is a disturbance ``w_t`` of (4.1) that the controller with memory then reacts to).

Everything is batched (``x0 (*B, nx)``; ``K``, ``k``, ``x̂``, ``û`` may carry their own batch
dimensions, which broadcast) and differentiable (no in-place writes).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import InitVar, dataclass

import torch

from anticipatory.control.validation import check_batch_shapes, check_dynamics, check_tensor

__all__ = ["FeedbackLaw"]


def _mv(M: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return (M @ v.unsqueeze(-1)).squeeze(-1)  # (*B, n, m) x (*B, m) -> (*B, n)


@dataclass(frozen=True)
class FeedbackLaw:
    """``u_t = û_t + Σ_{s≤t} K_{t,s} (x_s − x̂_s) + k_t`` on ``N`` stacked steps.

    Attributes:
        K: ``(*B, N*nu, N*nx)`` lower block-triangular feedback with memory.
        k: ``(*B, N*nu)`` feedforward.
        nx, nu: state and control dimensions.
        x_ref: ``(*B, N, nx)`` nominal states ``x̂`` (``None``: zero).
        u_ref: ``(*B, N, nu)`` nominal controls ``û`` (``None``: zero).
        validate: (constructor only) check shapes and finiteness; a solver passing its own
            output may skip it (e.g. a line search that discards non-finite rollouts).
    """

    K: torch.Tensor
    k: torch.Tensor
    nx: int
    nu: int
    x_ref: torch.Tensor | None = None
    u_ref: torch.Tensor | None = None
    validate: InitVar[bool] = True

    def __post_init__(self, validate: bool) -> None:
        for name in ("nx", "nu"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if not validate:
            return
        check_tensor("K", self.K, 2)
        check_tensor("k", self.k, 1)
        rows, cols = self.K.shape[-2:]
        if rows % self.nu or cols % self.nx or rows // self.nu != cols // self.nx:
            raise ValueError(f"K must have shape (*B, N*{self.nu}, N*{self.nx}), got {tuple(self.K.shape)}")
        N = rows // self.nu
        if self.k.shape[-1] != N * self.nu:
            raise ValueError(f"k must have shape (*B, {N * self.nu}), got {tuple(self.k.shape)}")
        shapes = {"K": self.K.shape[:-2], "k": self.k.shape[:-1]}
        for name, ref, n in (("x_ref", self.x_ref, self.nx), ("u_ref", self.u_ref, self.nu)):
            if ref is not None:
                check_tensor(name, ref, 2)
                if ref.shape[-2:] != (N, n):
                    raise ValueError(f"{name} must have shape (*B, {N}, {n}), got {tuple(ref.shape)}")
                shapes[name] = ref.shape[:-2]
        check_batch_shapes(**shapes)

    @property
    def N(self) -> int:
        """Number of stacked time steps."""
        return self.K.shape[-2] // self.nu

    def blocks(self) -> torch.Tensor:
        """``K`` as blocks ``(*B, N, N, nu, nx)``: ``[..., t, s, :, :] = K_{t,s}``."""
        K = self.K.reshape(*self.K.shape[:-2], self.N, self.nu, self.N, self.nx)  # (*B, N, nu, N, nx)
        return K.transpose(-3, -2)

    def with_feedforward(self, k: torch.Tensor) -> FeedbackLaw:
        """The same law with another feedforward ``k (*B, N*nu)`` (e.g. from an adaptation map)."""
        return FeedbackLaw(self.K, k, self.nx, self.nu, self.x_ref, self.u_ref)

    # ------------------------------------------------------------------------------ rollouts
    def _check_x0_w(self, x0: torch.Tensor, w: torch.Tensor | None) -> None:
        check_tensor("x0", x0, 1)
        if x0.shape[-1] != self.nx:
            raise ValueError(f"x0 must have shape (*B, {self.nx}), got {tuple(x0.shape)}")
        shapes = {"K": self.K.shape[:-2], "x0": x0.shape[:-1]}
        if w is not None:
            check_tensor("w", w, 2)
            if w.shape[-2:] != (self.N - 1, self.nx):
                raise ValueError(f"w must have shape (*B, {self.N - 1}, {self.nx}) (w_0..w_(N-2)), "
                                 f"got {tuple(w.shape)}")  # fmt: skip
            shapes["w"] = w.shape[:-2]
        check_batch_shapes(**shapes)

    def _run(
        self,
        step: Callable[[int, torch.Tensor, torch.Tensor], torch.Tensor],
        x0: torch.Tensor,
        w: torch.Tensor | None,
        project: Callable[[int, torch.Tensor], torch.Tensor] | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        nx, nu, N = self.nx, self.nu, self.N
        xs, us, dxs = [x0], [], []
        for t in range(N):
            dxs.append(xs[-1] if self.x_ref is None else xs[-1] - self.x_ref[..., t, :])
            hist = torch.cat(torch.broadcast_tensors(*dxs), dim=-1)  # (*B, (t+1) nx): x_0 − x̂_0 .. x_t − x̂_t
            u = _mv(self.K[..., t * nu : (t + 1) * nu, : (t + 1) * nx], hist) + self.k[..., t * nu : (t + 1) * nu]
            if self.u_ref is not None:
                u = u + self.u_ref[..., t, :]
            us.append(u)
            if t < N - 1:
                xn = step(t, xs[-1], u)
                if w is not None:
                    xn = xn + w[..., t, :]
                if project is not None:
                    xn = project(t, xn)
                xs.append(xn)
        xs = torch.broadcast_tensors(*xs)
        us = torch.broadcast_tensors(*us)
        return torch.stack(xs, dim=-2), torch.stack(us, dim=-2)

    def rollout(
        self,
        A: torch.Tensor,
        B: torch.Tensor,
        x0: torch.Tensor,
        w: torch.Tensor | None = None,
        project: Callable[[int, torch.Tensor], torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Closed loop on ``x_{t+1} = A_t x_t + B_t u_t + w_t``, ``t = 0..N-2`` (Eq. 4.1).

        Args:
            A: ``(*B, nx, nx)`` (time-invariant) or ``(*B, N-1, nx, nx)`` (time-varying; a 3-D ``A``
                is read as time-varying). B: ``(*B, nx, nu)`` or ``(*B, N-1, nx, nu)`` likewise.
            x0: ``(*B, nx)`` initial state.
            w: ``(*B, N-1, nx)`` additive disturbances ``w_0..w_{N-2}`` (zero if ``None``).
            project: optional ``project(t, x_{t+1}) -> x_{t+1}`` applied after each step.

        Returns:
            x: ``(*B, N, nx)``; u: ``(*B, N, nu)`` (``u_{N-1}`` acts on nothing, as in Section 4.2).
        """
        check_tensor("A", A, 2)
        steps = self.N - 1 if A.ndim == 2 else None
        At, Bt, T = check_dynamics(A, B, steps, horizon_hint="a (nx, nx) A")
        if T != self.N - 1:
            raise ValueError(f"A and B must hold N-1 = {self.N - 1} steps (the law has N = {self.N}), got {T}")
        if (At.shape[-2], Bt.shape[-1]) != (self.nx, self.nu):
            raise ValueError(f"A, B must be (.., {self.nx}, {self.nx}), (.., {self.nx}, {self.nu}), "
                             f"got {tuple(A.shape)}, {tuple(B.shape)}")  # fmt: skip
        self._check_x0_w(x0, w)
        check_batch_shapes(K=self.K.shape[:-2], A=At.shape[:-3], x0=x0.shape[:-1])

        def step(t, x, u):
            return _mv(At[..., t, :, :], x) + _mv(Bt[..., t, :, :], u)

        return self._run(step, x0, w, project)

    def rollout_nonlinear(
        self,
        f: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        x0: torch.Tensor,
        w: torch.Tensor | None = None,
        project: Callable[[int, torch.Tensor], torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Closed loop on ``x_{t+1} = f(x_t, u_t) + w_t`` (iSLS, Algorithm 5).

        Args:
            f: ``f(x (*B, nx), u (*B, nu)) -> (*B, nx)``.
            x0, w, project: as in :meth:`rollout`.

        Returns:
            x: ``(*B, N, nx)``; u: ``(*B, N, nu)``.
        """
        if not callable(f):
            raise TypeError("f must be a callable f(x, u) -> x_next")
        self._check_x0_w(x0, w)
        return self._run(lambda t, x, u: f(x, u), x0, w, project)
