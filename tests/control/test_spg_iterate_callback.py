"""anticipatory.control.spg: the opt-in per-iteration ``iterate_callback`` of spg/alspg (issue 12).

Checked: results are identical with and without the callback; the callback sees every iteration
with nondecreasing counters, its last iterate is the returned solution, and that solution matches
the closed-form optimum of an equality-constrained QP (numpy)."""

import numpy as np
import torch

from anticipatory.control.projections import BoxInside, ZeroSet
from anticipatory.control.spg import Constraint, alspg, spg

D = torch.float64


def _quadratic(a: torch.Tensor, w: torch.Tensor):
    return lambda x: (w * (x - a) ** 2).sum(-1)


def test_spg_callback_sees_every_iteration_and_changes_nothing():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(3, 6, generator=g, dtype=D) * 2
    w = torch.rand(3, 6, generator=g, dtype=D) + 0.1
    box = BoxInside(torch.ones(6, dtype=D), torch.zeros(6, dtype=D))
    rows = []
    res = spg(_quadratic(a, w), torch.zeros(3, 6, dtype=D), box, eps=1e-10, max_iter=500,
              iterate_callback=lambda x, nf, nj: rows.append((x.clone(), nf.clone(), nj.clone())))  # fmt: skip
    ref = spg(_quadratic(a, w), torch.zeros(3, 6, dtype=D), box, eps=1e-10, max_iter=500)
    assert torch.equal(res.x, ref.x) and torch.equal(res.n_f, ref.n_f) and torch.equal(res.n_j, ref.n_j)
    assert len(rows) == int(res.iterations.max())
    nf = torch.stack([r[1] for r in rows])
    assert (nf.diff(dim=0) >= 0).all()
    assert torch.equal(rows[-1][0], res.x) and torch.equal(rows[-1][1], res.n_f) and torch.equal(rows[-1][2], res.n_j)
    # separable box QP: the optimum is the clipped unconstrained minimiser
    np.testing.assert_allclose(res.x.numpy(), a.clamp(-1, 1).numpy(), atol=1e-8)


def test_alspg_callback_counters_and_closed_form():
    g = torch.Generator().manual_seed(1)
    n = 5
    a = torch.randn(2, n, generator=g, dtype=D)
    cons = [Constraint(lambda x: x.sum(-1, keepdim=True) - 1.0, ZeroSet(), "sum")]
    rows = []

    def cb(x, nf, nj):
        rows.append((x.clone(), nf.clone(), nj.clone()))

    res = alspg(_quadratic(a, torch.ones(n, dtype=D)), torch.zeros(2, n, dtype=D), cons, eps=1e-9, eps_con=1e-9,
                iterate_callback=cb)  # fmt: skip
    ref = alspg(_quadratic(a, torch.ones(n, dtype=D)), torch.zeros(2, n, dtype=D), cons, eps=1e-9, eps_con=1e-9)
    assert torch.equal(res.x, ref.x) and torch.equal(res.n_f, ref.n_f) and torch.equal(res.n_j, ref.n_j)
    assert len(rows) == int(res.inner_iterations.max())
    nf = torch.stack([r[1] for r in rows])
    nj = torch.stack([r[2] for r in rows])
    assert (nf.diff(dim=0) >= 0).all() and (nj.diff(dim=0) >= 0).all()
    assert (nf[-1] <= res.n_f).all() and (nj[-1] == res.n_j).all()  # + the outer loop's evaluations
    assert torch.equal(rows[-1][0], res.x)
    x_star = a.numpy() - (a.numpy().sum(-1, keepdims=True) - 1.0) / n  # projection onto sum x = 1
    np.testing.assert_allclose(res.x.numpy(), x_star, atol=1e-6)
