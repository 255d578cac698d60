"""The compiled pusher-slider step and Jacobians (anticipatory.control.compiled_pushing) against the torch path
and against central finite differences."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from anticipatory.control.dynamics import PusherSliderParams, PushMode, pusher_slider_mode, pusher_slider_step
from anticipatory.control.pushing import PUSHING_PARAMS, pusher_slider_jacobians

pytest.importorskip("numba")
from anticipatory.control import compiled_pushing as cp  # noqa: E402

D = torch.float64
DT = 0.05


def _states(n=4000, seed=0, params=PUSHING_PARAMS):
    """Pusher positions around the whole slider (all four faces, corners, in and out of contact,
    some penetrating) with velocities pointing in every direction: every mode of Table A.1."""
    g = torch.Generator().manual_seed(seed)
    r = params.r_s + params.r_p
    ang = 2 * torch.pi * torch.rand(n, generator=g, dtype=D)
    # positions on a square of half side r ± 3 mm (pusher centre touching a face)
    s = torch.maximum(ang.cos().abs(), ang.sin().abs())
    rad = (r + 3e-3 * (2 * torch.rand(n, generator=g, dtype=D) - 1)) / s
    q_f = torch.stack([rad * ang.cos(), rad * ang.sin()], -1)
    v = -0.05 * q_f / q_f.norm(dim=-1, keepdim=True) + 0.04 * torch.randn(n, 2, generator=g, dtype=D)
    q_s = torch.randn(n, 3, generator=g, dtype=D) * torch.tensor([0.1, 0.1, 2.0], dtype=D)
    u = torch.randn(n, 2, generator=g, dtype=D)
    return torch.cat([q_s, q_f, v], -1), u


def _torch_step(x, u, params):
    with torch.enable_grad():  # an input that requires grad takes the torch path
        return pusher_slider_step(x.clone().requires_grad_(), u, DT, params).detach()


def _torch_jacobians(x, u, params):
    with torch.enable_grad():
        A, B = pusher_slider_jacobians(x.clone().requires_grad_(), u, DT, params)
    return A.detach(), B.detach()


@pytest.mark.parametrize("project", [False, True])
def test_step_equals_torch_path_in_every_mode(project):
    params = replace(PUSHING_PARAMS, project_contact=project)
    x, u = _states(params=params)
    modes = pusher_slider_mode(x, params)
    assert all(bool((modes == m).sum() > 50) for m in PushMode)  # every mode well represented
    ref = _torch_step(x, u, params)
    got = cp.step(x, u, DT, params)
    np.testing.assert_allclose(got.numpy(), ref.numpy(), rtol=0, atol=1e-14)
    # the public step dispatches to the kernel for float64 CPU tensors without autograd
    assert cp.available(x, u)
    np.testing.assert_allclose(pusher_slider_step(x, u, DT, params).numpy(), ref.numpy(), rtol=0, atol=1e-14)


@pytest.mark.parametrize("project", [False, True])
def test_jacobians_equal_torch_forward_mode(project):
    params = replace(PUSHING_PARAMS, project_contact=project)
    x, u = _states(seed=1, params=params)
    A_ref, B_ref = _torch_jacobians(x, u, params)
    A, B = cp.jacobians(x, u, DT, params)
    np.testing.assert_allclose(A.numpy(), A_ref.numpy(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(B.numpy(), B_ref.numpy(), rtol=1e-12, atol=1e-12)
    A2, B2 = pusher_slider_jacobians(x, u, DT, params)  # dispatched
    np.testing.assert_array_equal(A2.numpy(), A.numpy())
    np.testing.assert_array_equal(B2.numpy(), B.numpy())


def test_jacobians_match_central_differences_inside_a_mode():
    params = PUSHING_PARAMS
    x, u = _states(n=3000, seed=2, params=params)
    A, B = cp.jacobians(x, u, DT, params)
    z = torch.cat([x, u], -1).numpy()
    eps = 1e-6
    J = np.zeros((z.shape[0], 7, 9))
    same = np.ones(z.shape[0], dtype=bool)
    m0 = pusher_slider_mode(x, params).numpy()
    for j in range(9):
        zp, zm = z.copy(), z.copy()
        zp[:, j] += eps
        zm[:, j] -= eps
        xp, up = torch.from_numpy(zp[:, :7]), torch.from_numpy(zp[:, 7:])
        xm, um = torch.from_numpy(zm[:, :7]), torch.from_numpy(zm[:, 7:])
        # only samples whose mode (and face) is the same on both sides compare to a difference
        same &= (pusher_slider_mode(xp, params).numpy() == m0) & (pusher_slider_mode(xm, params).numpy() == m0)
        J[:, :, j] = ((pusher_slider_step(xp, up, DT, params) - pusher_slider_step(xm, um, DT, params)).numpy()
                      / (2 * eps))  # fmt: skip
    assert same.mean() > 0.9
    got = torch.cat([A, B], -1).numpy()
    np.testing.assert_allclose(got[same], J[same], rtol=1e-6, atol=1e-7)


def test_dispatch_rules():
    x, u = _states(n=10)
    assert cp.available(x, u)
    assert not cp.available(x.float(), u.float())  # float32: torch path
    with torch.enable_grad():
        assert not cp.available(x.clone().requires_grad_(), u)
        xg = x.clone().requires_grad_()
        pusher_slider_step(xg, u, DT, PusherSliderParams()).sum().backward()  # torch path keeps the graph
        assert xg.grad is not None and torch.isfinite(xg.grad).all()
    # broadcast batch shapes are served as the torch step does
    got = cp.step(x[:1], u, DT, PUSHING_PARAMS)
    np.testing.assert_allclose(got.numpy(), _torch_step(x[:1].expand(10, 7), u, PUSHING_PARAMS).numpy(), atol=1e-14)
