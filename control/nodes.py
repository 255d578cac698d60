"""Batched evaluation of a nonlinear OCP's nodes: dynamics, costs and their derivatives at every
``(problem, time step)`` at once (issue 26).

An iteration of a multiple-shooting solver (:mod:`anticipatory.control.multiple_shooting`) needs,
at all ``N·T`` nodes, ``f(x_t, u_t)``, ``A_t = ∂f/∂x``, ``B_t = ∂f/∂u`` and the running cost with its
gradient and Hessian, plus the terminal cost's at ``N`` nodes. The nodes are independent, so the
callables are evaluated once on the whole ``(N·T)`` batch and the derivatives come from batched
reverse-mode autodiff over that batch — no per-time-step Python, no ``vmap``: the node batch is
replicated once per Jacobian/Hessian row and each replica back-propagates its own unit vector, so
an iteration costs two autograd calls in all (the cost gradients with their graph, then every row
of ``[A B]``, ``∇²c`` and ``∇²c_T`` at once). On a CPU the per-call overhead of ``torch.func``'s
``vmap``/``jacfwd`` and of each autograd call, not the arithmetic, is what a node batch costs.

Faster paths for users who give more: a running/terminal cost with a ``derivatives`` method
(e.g. :class:`~anticipatory.control.ilqr.QuadraticRunningCost`) and a ``jacobians`` callable for
the dynamics are used instead of autodiff.

Requirement on the callables (documented on :func:`anticipatory.control.ilqr.ilqr` too): they treat
every leading dimension as a batch of independent nodes — node ``i``'s output depends on node ``i``'s
input only (no sums or means across the batch).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

__all__ = ["NodeDerivatives", "NodeEvaluator"]


class NodeDerivatives:
    """Values and derivatives at all nodes of ``N`` problems with horizon ``T``.

    Attributes:
        f: ``(N, T, n)`` dynamics ``f(x_t, u_t)``; A ``(N, T, n, n)``; B ``(N, T, n, m)``;
        l: ``(N, T)`` running costs; lx ``(N, T, n)``, lu ``(N, T, m)``, lxx ``(N, T, n, n)``,
        lux ``(N, T, m, n)``, luu ``(N, T, m, m)``; lT ``(N,)`` terminal cost, vT ``(N, n)``, VT ``(N, n, n)``.
    """

    __slots__ = ("f", "A", "B", "l", "lx", "lu", "lxx", "lux", "luu", "lT", "vT", "VT")

    def __init__(self, **kw: Tensor) -> None:
        for k, v in kw.items():
            setattr(self, k, v)


def _onehot(k: int, P: int, width: int, offset: int, like: Tensor) -> Tensor:
    """``(k, P, width)`` cotangents: replica ``i`` carries ``e_{offset+i}`` at every node."""
    e = like.new_zeros(k, 1, width)
    e[torch.arange(k), 0, offset + torch.arange(k)] = 1.0
    return e.expand(k, P, width)


class NodeEvaluator:
    """Evaluates ``dynamics``, ``running_cost``, ``terminal_cost`` at all nodes in one call each.

    Args:
        dynamics: ``f(x (..., n), u (..., m)) -> (..., n)``.
        running_cost: ``c(x (..., n), u (..., m), t (...) long) -> (...)``; optional
            ``derivatives(x, u, t) -> (l_x, l_u, l_xx, l_ux, l_uu)``.
        terminal_cost: ``c_T(x (..., n)) -> (...)``; optional ``derivatives(x) -> (v_x, V_xx)``.
        jacobians: optional ``(x (..., n), u (..., m)) -> (A (..., n, n), B (..., n, m))``.
    """

    def __init__(self, dynamics: Callable, running_cost: Callable, terminal_cost: Callable,
                 jacobians: Callable | None = None) -> None:  # fmt: skip
        self.f, self.lt, self.lT, self.jacobians = dynamics, running_cost, terminal_cost, jacobians
        self._cots: dict = {}  # one-hot cotangents per shape

    # ------------------------------------------------------------------ values
    def values(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``f (*S, T, n)``, running costs ``(*S, T)``, terminal costs ``(*S,)`` for x ``(*S, T+1, n)``,
        u ``(*S, T, m)`` (any leading shape, e.g. line-search steps × problems)."""
        T = u.shape[-2]
        xs = x[..., :-1, :]
        t = torch.arange(T, device=u.device).expand(u.shape[:-1])
        return self.f(xs, u), self.lt(xs, u, t), self.lT(x[..., -1, :])

    # ------------------------------------------------------------------ derivatives
    def _cot(self, k: int, P: int, width: int, offset: int, like: Tensor) -> Tensor:
        key = (k, P, width, offset, like.dtype, like.device)
        c = self._cots.get(key)
        if c is None:
            if len(self._cots) > 16:
                self._cots.clear()
            c = self._cots[key] = _onehot(k, P, width, offset, like)
        return c

    def derivatives(self, x: Tensor, u: Tensor) -> NodeDerivatives:
        """All values and first/second derivatives at x ``(N, T+1, n)``, u ``(N, T, m)``.

        Rows of the Jacobians and Hessians by replicated reverse mode: the ``P = N·T`` nodes are
        evaluated ``n`` times for the dynamics (replica ``i`` back-propagates ``e_i``: row ``i`` of
        ``[A B]``) and ``n+m`` times for the running cost (replica ``i`` back-propagates ``e_i``
        through the cost's gradient: row ``i`` of the Hessian), the terminal cost ``n`` times; two
        autograd calls in all (the cost gradients with their graph, then every row at once)."""
        N, T, m = u.shape
        n = x.shape[-1]
        P = N * T
        xs = x[:, :-1].reshape(P, n).detach()
        us = u.reshape(P, m).detach()
        xT = x[:, -1].detach()
        ts = torch.arange(T, device=u.device).repeat(N)
        own_l = hasattr(self.lt, "derivatives")
        own_T = hasattr(self.lT, "derivatives")
        own_f = self.jacobians is not None
        outs, cots, leaves = [], [], []
        with torch.enable_grad():
            if own_f:
                fz = self.f(xs, us)
                A, B = self.jacobians(xs, us)
            else:
                zf = torch.cat([xs, us], -1).expand(n, P, n + m).clone().requires_grad_(True)  # (n, P, n+m)
                zf2 = zf.reshape(n * P, n + m)  # replicas folded into one batch dimension (2-D callables work)
                fr = self.f(zf2[:, :n], zf2[:, n:]).reshape(n, P, n)
                fz = fr[0]
                outs.append(fr)
                cots.append(self._cot(n, P, n, 0, fr))
                leaves.append(zf)
            first, first_in = [], []
            if own_l:
                l = self.lt(xs, us, ts)
                lx, lu, lxx, lux, luu = self.lt.derivatives(xs, us, ts)
            else:
                k = n + m
                zl = torch.cat([xs, us], -1).expand(k, P, k).clone().requires_grad_(True)  # (n+m, P, n+m)
                zl2 = zl.reshape(k * P, k)
                lr = self.lt(zl2[:, :n], zl2[:, n:], ts.repeat(k)).reshape(k, P)
                l = lr[0]
                first.append(lr.sum())
                first_in.append(zl)
            if own_T:
                lT = self.lT(xT)
                vT, VT = self.lT.derivatives(xT)
            else:
                xTr = xT.expand(n, N, n).clone().requires_grad_(True)  # (n, N, n)
                lTr = self.lT(xTr.reshape(n * N, n)).reshape(n, N)
                lT = lTr[0]
                first.append(lTr.sum())
                first_in.append(xTr)
            if first:
                grads = torch.autograd.grad(sum(first), first_in, create_graph=True, allow_unused=True)
                for leaf, g in zip(first_in, grads):
                    if g is None or not g.requires_grad:  # zero, or constant (linear cost): no Hessian graph
                        continue
                    outs.append(g)
                    cots.append(self._cot(leaf.shape[0], leaf.shape[1], leaf.shape[2], 0, g))
                    leaves.append(leaf)
                gl = {id(leaf): (torch.zeros_like(leaf) if g is None else g) for leaf, g in zip(first_in, grads)}
            rows = {}
            if outs:
                uniq = list({id(v): v for v in leaves}.values())
                got = torch.autograd.grad(outs, uniq, cots, allow_unused=True)  # one-hot cotangents: the rows
                rows = {id(v): (torch.zeros_like(v) if r is None else r) for v, r in zip(uniq, got)}
        if not own_f:
            J = rows[id(zf)].transpose(0, 1)  # (P, n, n+m): replica i → row i
            A, B = J[..., :n], J[..., n:]
        if not own_l:
            g = gl[id(zl)][0].detach()
            H = rows.get(id(zl), torch.zeros_like(zl)).transpose(0, 1)  # (P, n+m, n+m)
            H = 0.5 * (H + H.mT)
            lx, lu = g[:, :n], g[:, n:]
            lxx, lux, luu = H[:, :n, :n], H[:, n:, :n], H[:, n:, n:]
        if not own_T:
            vT = gl[id(xTr)][0].detach()
            VT = rows.get(id(xTr), torch.zeros_like(xTr)).transpose(0, 1)
            VT = 0.5 * (VT + VT.mT)
        return NodeDerivatives(
            f=fz.detach().reshape(N, T, n), A=A.detach().reshape(N, T, n, n), B=B.detach().reshape(N, T, n, m),
            l=l.detach().reshape(N, T), lx=lx.detach().reshape(N, T, n), lu=lu.detach().reshape(N, T, m),
            lxx=lxx.detach().reshape(N, T, n, n), lux=lux.detach().reshape(N, T, m, n),
            luu=luu.detach().reshape(N, T, m, m), lT=lT.detach().reshape(N), vT=vT.detach().reshape(N, n),
            VT=VT.detach().reshape(N, n, n),
        )  # fmt: skip
