"""Compiled forward kinematics of a pytorch-kinematics chain, with its analytical vector-Jacobian.

pytorch-kinematics' batched forward kinematics (``Chain.forward_kinematics_tensor``) is a sequence
of small tensor ops per tree level (Rodrigues per joint, a ``where`` per joint type, one batched
matmul per level); for a 21-joint humanoid and a batch of 25 that is ≈ 2.7 ms of op dispatch per
call, ~70 % of the time of the high-DoF IK of Section 3.5.3 (ALSPG evaluates the kinematics ~10⁴
times per start). :class:`TreeKinematics` runs the same product of transforms as one machine-code
loop over the batch (numba, the ``fast`` extra), and :func:`forward_kinematics` attaches an exact
backward computed the same way:

- forward, per frame ``f`` in topological order: ``W_f = W_{p(f)} O_f J_f(θ_{j(f)})`` with ``O_f`` the
  chain's static offset, ``J_f`` the rotation ``exp(θ [a]×)`` (Rodrigues) of a revolute joint, the
  translation ``θ a`` of a prismatic one, identity when fixed;
- backward: reverse mode of that product (:func:`_vjp`): the adjoints ``Ḡ_f = G_f + Σ_c Ḡ_c L_cᵀ``
  accumulated leaves → root, and ``∂L/∂θ_{j(f)} += ⟨O_fᵀ W_{p(f)}ᵀ Ḡ_f, J_f'(θ)⟩``, O(frames) per
  sample. No inverse and no unit-axis / orthogonality assumption: it is the exact derivative of the
  forward map. (pytorch-kinematics' own analytical backward takes ``∂W_d/∂θ`` as the world twist of a
  unit axis; the MuJoCo humanoid's axes, read from float32, are unit only to ~5e-8, and its gradient
  is then ~1e-6 off the finite differences, where this one agrees to ~1e-9.)

Equal to the chain's own kinematics to round-off and to finite differences (tested against both).
:func:`forward_kinematics` falls back to the chain (plain autograd) for anything but float64 /
float32 CPU tensors, without numba, and inside ``torch.func`` transforms; its backward is
once-differentiable (a double backward raises: call the chain for that).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from anticipatory.control.compiled import HAVE_NUMBA, njit

__all__ = ["TreeKinematics", "forward_kinematics"]

_FIXED, _REVOLUTE, _PRISMATIC = 0, 1, 2  # pytorch-kinematics' joint_type_indices


@njit(cache=True)
def _joint_transform(kind, a, th, J):  # pragma: no cover - compiled
    """``J (4, 4) ←`` the joint's transform: Rodrigues ``exp(th [a]×)``, translation ``th a``, or I."""
    for i in range(4):
        for k in range(4):
            J[i, k] = 1.0 if i == k else 0.0
    if kind == _REVOLUTE:
        c, s = np.cos(th), np.sin(th)
        v = 1.0 - c
        x, y, z = a[0], a[1], a[2]
        J[0, 0] = c + x * x * v
        J[0, 1] = x * y * v - z * s
        J[0, 2] = x * z * v + y * s
        J[1, 0] = y * x * v + z * s
        J[1, 1] = c + y * y * v
        J[1, 2] = y * z * v - x * s
        J[2, 0] = z * x * v - y * s
        J[2, 1] = z * y * v + x * s
        J[2, 2] = c + z * z * v
    elif kind == _PRISMATIC:
        J[0, 3] = th * a[0]
        J[1, 3] = th * a[1]
        J[2, 3] = th * a[2]


@njit(cache=True)
def _fk(th, order, parent, offsets, jidx, kind, axes, W):  # pragma: no cover - compiled
    """``W (F, B, 4, 4)`` ← the world transforms of every frame for ``th (B, n)``."""
    B = th.shape[0]
    J = np.empty((4, 4))
    L = np.empty((4, 4))
    for b in range(B):
        for f in order:
            _joint_transform(kind[f], axes[jidx[f]], th[b, jidx[f]], J)
            O = offsets[f]
            for i in range(4):
                for k in range(4):
                    L[i, k] = O[i, 0] * J[0, k] + O[i, 1] * J[1, k] + O[i, 2] * J[2, k] + O[i, 3] * J[3, k]
            p = parent[f]
            if p < 0:
                W[f, b] = L
            else:
                P = W[p, b]
                for i in range(4):
                    for k in range(4):
                        W[f, b, i, k] = P[i, 0] * L[0, k] + P[i, 1] * L[1, k] + P[i, 2] * L[2, k] + P[i, 3] * L[3, k]


@njit(cache=True)
def _joint_derivative(kind, a, th, D):  # pragma: no cover - compiled
    """``D (4, 4) ←`` ∂J/∂θ of :func:`_joint_transform` (exact for any axis, unit or not)."""
    for i in range(4):
        for k in range(4):
            D[i, k] = 0.0
    if kind == _REVOLUTE:  # J = c I + (1 − c) a aᵀ + s [a]×  →  J' = −s I + s a aᵀ + c [a]×
        c, s = np.cos(th), np.sin(th)
        for i in range(3):
            for k in range(3):
                D[i, k] = s * a[i] * a[k]
            D[i, i] -= s
        D[0, 1] -= c * a[2]
        D[0, 2] += c * a[1]
        D[1, 0] += c * a[2]
        D[1, 2] -= c * a[0]
        D[2, 0] -= c * a[1]
        D[2, 1] += c * a[0]
    elif kind == _PRISMATIC:
        D[0, 3], D[1, 3], D[2, 3] = a[0], a[1], a[2]


@njit(cache=True)
def _matmul4(X, Y, Z, tx, ty):  # pragma: no cover - compiled
    """``Z ← op(X) op(Y)`` for 4 × 4 matrices, ``op`` the transpose where ``tx`` / ``ty``."""
    for i in range(4):
        for k in range(4):
            acc = 0.0
            for m in range(4):
                x = X[m, i] if tx else X[i, m]
                y = Y[k, m] if ty else Y[m, k]
                acc += x * y
            Z[i, k] = acc


@njit(cache=True)
def _vjp(W, G, th, order, parent, offsets, jidx, kind, axes, out):  # pragma: no cover - compiled
    """``out (B, n) ←`` ∂L/∂θ from ``G = ∂L/∂W (F, B, 4, 4)``: reverse mode of :func:`_fk`.

    With ``W_f = W_{p(f)} L_f``, ``L_f = O_f J_f(θ)``: the total adjoint ``Ḡ_f = G_f + Σ_{c child}
    Ḡ_c L_cᵀ`` (leaves first), then ``∂L/∂θ_{j(f)} += ⟨O_fᵀ W_{p(f)}ᵀ Ḡ_f, J_f'(θ)⟩`` — no inverse
    and no orthogonality assumed, so it is the exact derivative of the forward map."""
    F, B = W.shape[0], W.shape[1]
    Gb = np.empty((F, 4, 4))
    J = np.empty((4, 4))
    Lf = np.empty((4, 4))
    D = np.empty((4, 4))
    X = np.empty((4, 4))
    Y = np.empty((4, 4))
    for b in range(B):
        for j in range(out.shape[1]):
            out[b, j] = 0.0
        for f in range(F):
            Gb[f] = G[f, b]
        for n in range(order.shape[0] - 1, -1, -1):
            f = order[n]
            p = parent[f]
            k = kind[f]
            if p < 0 and k == _FIXED:
                continue
            t = th[b, jidx[f]]
            if p >= 0:
                _joint_transform(k, axes[jidx[f]], t, J)
                _matmul4(offsets[f], J, Lf, False, False)
                _matmul4(Gb[f], Lf, X, False, True)  # Ḡ_f L_fᵀ into the parent
                for i in range(4):
                    for m in range(4):
                        Gb[p, i, m] += X[i, m]
            if k == _FIXED:
                continue
            if p >= 0:
                _matmul4(W[p, b], Gb[f], X, True, False)  # W_pᵀ Ḡ_f
            else:
                for i in range(4):
                    for m in range(4):
                        X[i, m] = Gb[f, i, m]
            _matmul4(offsets[f], X, Y, True, False)  # O_fᵀ W_pᵀ Ḡ_f
            _joint_derivative(k, axes[jidx[f]], t, D)
            g = 0.0
            for i in range(4):
                for m in range(4):
                    g += Y[i, m] * D[i, m]
            out[b, jidx[f]] += g


@dataclass(frozen=True)
class TreeKinematics:
    """The structure of a kinematic tree (from a pytorch-kinematics chain) as numpy arrays.

    Attributes: ``order (F,)`` frames parents-first; ``parent (F,)`` (−1 for a root); ``offsets
    (F, 4, 4)`` static offset (link offset @ joint offset); ``joint (F,)`` the joint driving each
    frame (0 for a fixed one); ``kind (F,)`` 0 fixed / 1 revolute / 2 prismatic; ``axes (n, 3)``.
    """

    order: np.ndarray
    parent: np.ndarray
    offsets: np.ndarray
    joint: np.ndarray
    kind: np.ndarray
    axes: np.ndarray

    @classmethod
    def from_chain(cls, chain) -> TreeKinematics:
        """Read the structure pytorch-kinematics (≥ 0.10) stores for its batched kinematics.

        Raises ``TypeError`` when ``chain`` does not carry it (another pytorch-kinematics version):
        use ``chain.forward_kinematics_tensor`` then."""
        names = ("_static_offsets", "_joint_indices_clamped", "joint_type_indices", "_direct_parent_idx",
                 "_bfs_levels", "axes")  # fmt: skip
        if not all(hasattr(chain, n) for n in names):
            raise TypeError("chain must be a pytorch_kinematics Chain (>= 0.10) with its batched-FK structure")
        f64 = lambda t: np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float64)  # noqa: E731
        i64 = lambda t: np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.int64)  # noqa: E731
        order = np.concatenate([i64(level).reshape(-1) for level in chain._bfs_levels])
        kind = i64(chain.joint_type_indices)
        if ((kind < 0) | (kind > 2)).any():
            raise TypeError("chain has joints of a type other than fixed / revolute / prismatic")
        return cls(order, i64(chain._direct_parent_idx), f64(chain._static_offsets),
                   i64(chain._joint_indices_clamped), kind, f64(chain.axes))  # fmt: skip

    @property
    def n_frames(self) -> int:
        return int(self.parent.shape[0])

    @property
    def n_joints(self) -> int:
        return int(self.axes.shape[0])

    def forward(self, th: np.ndarray) -> np.ndarray:
        """World transforms ``(F, B, 4, 4)`` for joint values ``th (B, n)`` (float64 numpy)."""
        th = np.ascontiguousarray(th, dtype=np.float64)
        if th.ndim != 2 or th.shape[1] != self.n_joints:
            raise ValueError(f"th must have shape (B, {self.n_joints}), got {th.shape}")
        W = np.empty((self.n_frames, th.shape[0], 4, 4))
        _fk(th, self.order, self.parent, self.offsets, self.joint, self.kind, self.axes, W)
        return W

    def vjp(self, th: np.ndarray, W: np.ndarray, G: np.ndarray) -> np.ndarray:
        """``∂L/∂θ (B, n)`` at ``th (B, n)`` from its transforms ``W = forward(th)`` and ``G = ∂L/∂W``."""
        th = np.ascontiguousarray(th, dtype=np.float64)
        out = np.empty((W.shape[1], self.n_joints))
        G = np.ascontiguousarray(G, dtype=np.float64)
        _vjp(W, G, th, self.order, self.parent, self.offsets, self.joint, self.kind, self.axes, out)
        return out


class _CompiledFK(torch.autograd.Function):
    @staticmethod
    def forward(ctx, th: torch.Tensor, tree: TreeKinematics) -> torch.Tensor:
        q = th.detach().cpu().numpy()
        W = tree.forward(q)
        ctx.tree, ctx.q, ctx.W = tree, q, W
        return torch.from_numpy(W).to(th.dtype)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):
        g = ctx.tree.vjp(ctx.q, ctx.W, grad.detach().cpu().numpy())
        return torch.from_numpy(g).to(grad.dtype), None


def forward_kinematics(chain, th: torch.Tensor, tree: TreeKinematics | None = None) -> torch.Tensor:
    """``chain.forward_kinematics_tensor(th)`` — world transforms ``(F, B, 4, 4)`` of every frame
    for ``th (B, n)`` — through the compiled kernels when they apply (numba installed, a float32 /
    float64 CPU tensor, outside ``torch.func`` transforms), else through the chain itself.

    ``tree`` caches :meth:`TreeKinematics.from_chain` (build it once per chain)."""
    if not isinstance(th, torch.Tensor):
        raise TypeError(f"th must be a torch.Tensor, got {type(th).__name__}")
    usable = (HAVE_NUMBA and th.device.type == "cpu" and th.dtype in (torch.float32, torch.float64)
              and not torch._C._are_functorch_transforms_active())  # fmt: skip
    if not usable:  # plain autograd through the chain: exact, twice differentiable, functorch-safe
        return chain.forward_kinematics_tensor(th, analytical_grad=False)
    if tree is None:
        tree = TreeKinematics.from_chain(chain)
    if th.ndim != 2 or th.shape[1] != tree.n_joints:
        raise ValueError(f"th must have shape (B, {tree.n_joints}), got {tuple(th.shape)}")
    return _CompiledFK.apply(th, tree)
