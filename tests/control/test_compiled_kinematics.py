"""anticipatory.control.robots.compiled_kinematics: compiled FK vs pytorch-kinematics' own, its VJP vs autograd of the
chain and finite differences, gradcheck, batched vs loop, the input contract."""

import numpy as np
import pytest
import torch

pk = pytest.importorskip("pytorch_kinematics")

from anticipatory.control.compiled import HAVE_NUMBA  # noqa: E402
from anticipatory.control.robots.compiled_kinematics import TreeKinematics, forward_kinematics  # noqa: E402

D = torch.float64

# a tree with a branch, a fixed joint, a prismatic joint and non-axis-aligned, non-unit axes
URDF = """<robot name="t">
  <link name="base"/><link name="a"/><link name="b"/><link name="c"/><link name="d"/><link name="e"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0.1 0 0.2" rpy="0.3 -0.2 0.1"/><axis xyz="0 0 1"/><limit lower="-3" upper="3"
      effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="a"/><child link="b"/>
    <origin xyz="0 0.3 0" rpy="0 0.5 0"/><axis xyz="0.6 0.8 0.0000001"/><limit lower="-3" upper="3"
      effort="1" velocity="1"/></joint>
  <joint name="j3" type="prismatic"><parent link="b"/><child link="c"/>
    <origin xyz="0.2 0 0.1" rpy="0.1 0 0"/><axis xyz="1 0 0"/><limit lower="-1" upper="1"
      effort="1" velocity="1"/></joint>
  <joint name="f" type="fixed"><parent link="a"/><child link="d"/><origin xyz="0 0 0.4" rpy="0 0 1.0"/></joint>
  <joint name="j4" type="revolute"><parent link="d"/><child link="e"/>
    <origin xyz="0.05 0 0" rpy="0.2 0.3 0.4"/><axis xyz="0.267 0.535 0.802"/><limit lower="-3" upper="3"
      effort="1" velocity="1"/></joint>
</robot>"""

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="the compiled path needs numba")


def _chain():
    return pk.build_chain_from_urdf(URDF).to(dtype=D)


def _humanoid_chain():
    from anticipatory.experiments.ik.humanoid import Humanoid

    return Humanoid().chain


@pytest.fixture(scope="module", params=["tree", "humanoid"])
def chain(request):
    return _chain() if request.param == "tree" else _humanoid_chain()


def _q(chain, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return 2.0 * torch.rand(n, len(chain.get_joint_parameter_names()), generator=g, dtype=D) - 1.0


def test_forward_equals_the_chain(chain):
    q = _q(chain, 7)
    ref = chain.forward_kinematics_tensor(q, analytical_grad=False)
    out = forward_kinematics(chain, q)
    assert out.shape == ref.shape
    torch.testing.assert_close(out, ref, atol=1e-13, rtol=0)


def test_vjp_equals_autograd_of_the_chain_and_finite_differences(chain):
    q = _q(chain, 5, seed=1).requires_grad_()
    G = torch.randn(chain.forward_kinematics_tensor(q.detach()).shape, generator=torch.Generator().manual_seed(2),
                    dtype=D)  # fmt: skip
    ref, = torch.autograd.grad((chain.forward_kinematics_tensor(q, analytical_grad=False) * G).sum(), q)
    out, = torch.autograd.grad((forward_kinematics(chain, q) * G).sum(), q)
    torch.testing.assert_close(out, ref, atol=1e-11, rtol=1e-11)
    tree = TreeKinematics.from_chain(chain)
    qd, h = q.detach().numpy(), 1e-6
    fd = np.empty_like(qd)
    for j in range(qd.shape[1]):
        e = np.zeros_like(qd)
        e[:, j] = h
        fd[:, j] = (((tree.forward(qd + e) - tree.forward(qd - e)) / (2 * h)) * G.numpy()).sum((0, 2, 3))
    np.testing.assert_allclose(out.numpy(), fd, atol=1e-7)


def test_gradcheck():
    chain = _chain()
    tree = TreeKinematics.from_chain(chain)
    q = _q(chain, 3, seed=3).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: forward_kinematics(chain, x, tree), (q,), eps=1e-6, atol=1e-8)


def test_batched_equals_per_sample_loop():
    chain = _chain()
    q = _q(chain, 6, seed=4)
    batched = forward_kinematics(chain, q)
    loop = torch.cat([forward_kinematics(chain, q[i:i + 1]) for i in range(6)], dim=1)
    torch.testing.assert_close(batched, loop, atol=0, rtol=0)


def test_float32_and_fallbacks():
    chain = _chain()
    q = _q(chain, 2, seed=5)
    out32 = forward_kinematics(chain.to(dtype=torch.float32), q.float())
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out32.double(), chain.to(dtype=D).forward_kinematics_tensor(q), atol=1e-6, rtol=0)
    # inside torch.func transforms the chain's own path is taken (and differentiable)
    jac = torch.func.jacrev(lambda x: chain.forward_kinematics_tensor(x, analytical_grad=False).sum())(q)
    jac_c = torch.func.jacrev(lambda x: forward_kinematics(chain, x).sum())(q)
    torch.testing.assert_close(jac_c, jac, atol=1e-12, rtol=0)


def test_input_contract():
    chain = _chain()
    with pytest.raises(TypeError, match="th"):
        forward_kinematics(chain, np.zeros((1, 4)))
    with pytest.raises(ValueError, match="th"):
        forward_kinematics(chain, torch.zeros(1, 3, dtype=D))
    with pytest.raises(TypeError, match="chain"):
        TreeKinematics.from_chain(object())
