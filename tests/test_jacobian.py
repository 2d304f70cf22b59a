"""The one Jacobian routine (`tnctl.sim.jacobian`): central differences and autograd against the Tustin-Net's own
written-out forward mode, against a linear map whose Jacobians are known, and the method choice's refusals."""

import pytest
import torch
from conftest import random_tn

from tnctl.sim.dynamics import MujocoDynamics
from tnctl.sim.errors import ConfigError
from tnctl.sim.jacobian import autograd_jacobian, central_differences, jacobian_method, step_jacobian

T64 = torch.float64


def batch(b: int = 5, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return 0.5 * torch.randn(b, 4, generator=g, dtype=T64), 0.3 * torch.randn(b, 2, generator=g, dtype=T64)


def test_differences_and_autograd_equal_the_nets_own_jacobian_on_a_batch():
    tn = random_tn(3)
    x, u = batch()
    with torch.no_grad():
        f_own, j_own = tn.step_jacobian(x, u)
        f_fd, j_fd, none = central_differences(tn.step, x, u, 1e-6, center=True)
    f_ad, j_ad = autograd_jacobian(tn.step, x, u)
    assert none is None and j_fd.shape == (5, 4, 4)
    torch.testing.assert_close(f_fd, tn.step(x, u).detach(), rtol=0, atol=0)  # the centre row is the step itself
    torch.testing.assert_close(j_fd, j_own, rtol=0, atol=1e-8)
    torch.testing.assert_close(j_ad, j_own, rtol=0, atol=1e-12)
    torch.testing.assert_close(f_ad, f_own, rtol=0, atol=1e-14)


def test_differences_recover_a_linear_maps_matrices_in_state_and_torque():
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(4, 4, generator=g, dtype=T64), torch.randn(4, 2, generator=g, dtype=T64)
    x, u = batch(3)
    f, ja, jb = central_differences(lambda xx, uu: xx @ a.T + uu @ b.T, x, u, torch.tensor([1e-3, 2e-3, 1e-2, 1e-1, 1.0, 0.5]), wrt_u=True)
    assert f is None and jb is not None
    torch.testing.assert_close(ja, a.expand(3, 4, 4), rtol=0, atol=1e-12)
    torch.testing.assert_close(jb, b.expand(3, 4, 2), rtol=0, atol=1e-12)


def test_autograd_keeps_the_graph_when_asked_and_detaches_otherwise():
    tn = random_tn(4)
    x, u = batch(2)
    x = x.requires_grad_(True)
    _, j_keep = autograd_jacobian(tn.step, x, u, create_graph=True)
    (grad,) = torch.autograd.grad(j_keep.sum(), x)  # second derivatives of the net reach x
    assert torch.isfinite(grad).all() and grad.abs().max() > 0
    f, j = autograd_jacobian(tn.step, x, u)
    assert not f.requires_grad and not j.requires_grad


def test_the_method_is_the_models_own_else_autograd_else_differences(nominal):
    tn, mj = random_tn(0), MujocoDynamics(nominal)
    assert jacobian_method(tn, "auto", 4, 2) == "analytic"
    assert jacobian_method(mj, "auto", 4, 2) == "fd"  # MuJoCo's step has no graph
    x, u = batch(1)
    f, j = step_jacobian(mj, x, u, "fd")
    with torch.no_grad():
        _, j_net = step_jacobian(tn, x, u, "fd")
        _, j_own = step_jacobian(tn, x, u, "analytic")
    assert j.shape == (1, 4, 4) and torch.isfinite(j).all() and torch.equal(f, mj.step(x, u))
    torch.testing.assert_close(j_net, j_own, rtol=0, atol=1e-7)  # differences at fd_step * max(|x|, 1)
    with pytest.raises(ConfigError, match="has no step_jacobian"):
        jacobian_method(mj, "analytic", 4, 2)
    with pytest.raises(ConfigError, match="is not differentiable"):
        jacobian_method(mj, "autograd", 4, 2)
    with pytest.raises(ConfigError, match="valid: auto, analytic, autograd, fd"):
        jacobian_method(tn, "jacfwd", 4, 2)
