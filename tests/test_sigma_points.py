"""Sigma points, the unscented transform and the angle-aware mean/residual against filterpy and linear algebra."""

import math

import numpy as np
import pytest
import torch
from filterpy.kalman import JulierSigmaPoints as FpJulier
from filterpy.kalman import MerweScaledSigmaPoints as FpMerwe
from filterpy.kalman import unscented_transform as fp_ut

from tnctl.estimation.sigma_points import JulierSigmaPoints, MerweScaledSigmaPoints
from tnctl.estimation.unscented import AngleSpace, unscented_transform
from tnctl.estimation.update import cholesky_robust
from tnctl.sim.conventions import wrap_angle
from tnctl.sim.errors import ConfigError

T64 = torch.float64


def random_spd(rng: np.random.Generator, n: int, cond: float = 10.0) -> np.ndarray:
    q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return (q * np.geomspace(1.0, 1.0 / cond, n)) @ q.T


@pytest.mark.parametrize("n", [1, 4, 7])
@pytest.mark.parametrize("params", [(1e-3, 2.0, 0.0), (0.5, 2.0, 1.0), (1.0, 0.0, -1.0 / 2)])
def test_merwe_points_and_weights_equal_filterpy(n, params, rng):
    alpha, beta, kappa = params
    x, P = rng.standard_normal(n), random_spd(rng, n)
    ours = MerweScaledSigmaPoints(n, alpha, beta, kappa)
    ref = FpMerwe(n, alpha, beta, kappa)
    np.testing.assert_allclose(ours.Wm.numpy(), ref.Wm, rtol=1e-13)
    np.testing.assert_allclose(ours.Wc.numpy(), ref.Wc, rtol=1e-13)
    pts = ours.sigma_points(torch.tensor(x), torch.tensor(P)).numpy()
    np.testing.assert_allclose(pts, ref.sigma_points(x, P), rtol=0, atol=1e-12)
    assert ours.num_sigmas() == ref.num_sigmas()


@pytest.mark.parametrize(("n", "kappa"), [(4, 0.0), (4, -1.0), (3, 2.0)])
def test_julier_points_and_weights_equal_filterpy(n, kappa, rng):
    x, P = rng.standard_normal(n), random_spd(rng, n)
    ours, ref = JulierSigmaPoints(n, kappa), FpJulier(n, kappa)
    np.testing.assert_allclose(ours.Wm.numpy(), ref.Wm, rtol=1e-13)
    np.testing.assert_allclose(ours.Wc.numpy(), ref.Wc, rtol=1e-13)
    np.testing.assert_allclose(ours.sigma_points(torch.tensor(x), torch.tensor(P)).numpy(), ref.sigma_points(x, P), atol=1e-12)


@pytest.mark.parametrize("points", [MerweScaledSigmaPoints(5, 0.3, 2.0, 0.0), JulierSigmaPoints(5, 1.0)])
def test_unscented_transform_is_exact_for_affine_maps(points, rng):
    x, P = rng.standard_normal(5), random_spd(rng, 5, cond=1e3)
    A, b = rng.standard_normal((3, 5)), rng.standard_normal(3)
    noise = random_spd(rng, 3)
    sig = points.sigma_points(torch.tensor(x), torch.tensor(P))
    mean, cov = unscented_transform(sig @ torch.tensor(A).T + torch.tensor(b), points.Wm, points.Wc, torch.tensor(noise))
    np.testing.assert_allclose(mean.numpy(), A @ x + b, atol=1e-12)
    np.testing.assert_allclose(cov.numpy(), A @ P @ A.T + noise, atol=1e-12)


def test_unscented_transform_equals_filterpy_on_a_nonlinear_map_batched(rng):
    pts = MerweScaledSigmaPoints(4, 0.7, 2.0, 0.0)
    fp = FpMerwe(4, 0.7, 2.0, 0.0)
    xs = rng.standard_normal((3, 4))
    Ps = np.stack([random_spd(rng, 4) for _ in range(3)])
    sig = pts.sigma_points(torch.tensor(xs), torch.tensor(Ps))  # batched: (3, 9, 4)
    assert sig.shape == (3, 9, 4)
    f = lambda s: np.stack([np.sin(s[..., 0]) * s[..., 1], s[..., 2] ** 2, np.exp(0.3 * s[..., 3]), s[..., 0]], axis=-1)  # noqa: E731
    noise = 0.01 * np.eye(4)
    mean, cov = unscented_transform(torch.tensor(f(sig.numpy())), pts.Wm, pts.Wc, torch.tensor(noise))
    for i in range(3):
        m_ref, c_ref = fp_ut(f(fp.sigma_points(xs[i], Ps[i])), fp.Wm, fp.Wc, noise)
        np.testing.assert_allclose(mean[i].numpy(), m_ref, atol=1e-12)
        np.testing.assert_allclose(cov[i].numpy(), c_ref, atol=1e-12)


def np_circular_mean(sigmas: np.ndarray, wm: np.ndarray, k: int = 2) -> np.ndarray:
    """The plain atan2 circular mean of the first k entries (an independent implementation)."""
    out = wm @ sigmas
    out[:k] = np.arctan2(wm @ np.sin(sigmas[:, :k]), wm @ np.cos(sigmas[:, :k]))
    return out


def np_wrap_residual(a: np.ndarray, b: np.ndarray, k: int = 2) -> np.ndarray:
    d = a - b
    d[:k] = (d[:k] + np.pi) % (2 * np.pi) - np.pi
    return d


def test_angle_space_near_pi_equals_filterpy_with_circular_functions(rng):
    """Sigma points straddling +-pi: the wrapped UT equals filterpy's with circular mean and wrapped residuals."""
    space = AngleSpace(2)
    pts, fp = MerweScaledSigmaPoints(4, 1.0, 2.0, 0.0), FpMerwe(4, 1.0, 2.0, 0.0)
    x = np.array([math.pi - 0.01, -math.pi + 0.02, 0.3, -0.2])
    P = np.diag([0.05**2, 0.04**2, 0.1, 0.1])
    sig = pts.sigma_points(torch.tensor(x), torch.tensor(P))
    sig = torch.cat([wrap_angle(sig[:, :2]), sig[:, 2:]], dim=1)  # points on both sides of the cut
    assert (sig[:, 0] > 3.0).any() and (sig[:, 0] < -3.0).any()
    mean, cov = unscented_transform(sig, pts.Wm, pts.Wc, None, space.mean, space.residual)
    m_ref, c_ref = fp_ut(sig.numpy(), fp.Wm, fp.Wc, None, np_circular_mean, np_wrap_residual)
    np.testing.assert_allclose(wrap_angle(mean[:2] - torch.tensor(m_ref[:2])).numpy(), 0.0, atol=1e-12)
    np.testing.assert_allclose(mean[2:].numpy(), m_ref[2:], atol=1e-12)
    np.testing.assert_allclose(cov.numpy(), c_ref, atol=1e-12)
    np.testing.assert_allclose(cov.numpy(), P, rtol=5e-3)  # the wrapped transform recovers the spread
    # Without wrapping the same points give a mean far from the cut and a huge angle variance.
    naive_mean, naive_cov = unscented_transform(sig, pts.Wm, pts.Wc)
    assert abs(float(naive_mean[0]) - x[0]) > 0.5 and float(naive_cov[0, 0]) > 1.0


def test_circular_mean_stays_on_the_branch_of_the_central_point():
    space = AngleSpace(1)
    pts = torch.tensor([[3 * math.pi + 0.1], [3 * math.pi + 0.3], [3 * math.pi - 0.1]], dtype=T64)
    w = torch.tensor([0.5, 0.25, 0.25], dtype=T64)
    m = space.mean(pts, w)
    expected = 3 * math.pi + 0.1 + math.atan2(0.25 * math.sin(0.2) + 0.25 * math.sin(-0.2), 0.5 + 0.25 * math.cos(0.2) * 2)
    assert float(m) == pytest.approx(expected, abs=1e-13)


def test_cholesky_robust_repairs_indefinite_and_keeps_pd(rng):
    P = torch.tensor(random_spd(rng, 4))
    np.testing.assert_allclose(cholesky_robust(P).numpy(), torch.linalg.cholesky(P).numpy(), atol=1e-15)
    bad = torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=T64)  # eigenvalues 3, -1
    with pytest.raises(RuntimeError):
        torch.linalg.cholesky(bad)
    L = cholesky_robust(bad)
    rec = L @ L.T
    assert torch.isfinite(L).all()
    np.testing.assert_allclose(torch.linalg.eigvalsh(rec).numpy(), [3e-13, 3.0], rtol=1e-6, atol=1e-15)
    nan = torch.full((3, 3), float("nan"), dtype=T64)
    assert torch.isfinite(cholesky_robust(nan)).all()


def test_weights_are_differentiable_in_the_sigma_point_parameters():
    alpha = torch.tensor(0.6, dtype=T64, requires_grad=True)
    pts = MerweScaledSigmaPoints(4, alpha, 2.0, 0.5)
    P = torch.diag(torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=T64))
    loss = (pts.Wc * (pts.sigma_points(torch.zeros(4, dtype=T64), P)[:, 0] ** 3 + 1.0)).sum()
    loss.backward()

    def f(a: float) -> float:
        p = MerweScaledSigmaPoints(4, a, 2.0, 0.5)
        return float((p.Wc * (p.sigma_points(torch.zeros(4, dtype=T64), P)[:, 0] ** 3 + 1.0)).sum())

    fd = (f(0.6 + 1e-6) - f(0.6 - 1e-6)) / 2e-6
    assert alpha.grad is not None and abs(float(alpha.grad)) > 1e-3
    assert float(alpha.grad) == pytest.approx(fd, rel=1e-6)


@pytest.mark.parametrize(
    ("make", "field"), [(lambda: MerweScaledSigmaPoints(4, 0.0), "alpha"), (lambda: MerweScaledSigmaPoints(4, 1.0, 2.0, -4.0), "kappa"),
                   (lambda: JulierSigmaPoints(3, -3.0), "kappa")],
)  # fmt: skip
def test_bad_sigma_point_parameters_are_config_errors(make, field):
    with pytest.raises(ConfigError, match=field):
        make()
