"""Geometry: the homography warp, bilinear sampling, resizing and the cascade's hypotheses."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ctmvs_jax import geometry


def _camera(focal, cx, cy, translation=(0.0, 0.0, 0.0)):
    extrinsic = np.eye(4, dtype=np.float32)
    extrinsic[:3, 3] = translation
    intrinsic = np.array([[focal, 0, cx], [0, focal, cy], [0, 0, 1]], np.float32)
    proj = np.zeros((2, 4, 4), np.float32)
    proj[0] = extrinsic
    proj[1, :3, :3] = intrinsic
    proj[1, 3, 3] = 1
    return proj


def test_compose_projection():
    proj = _camera(100.0, 20.0, 10.0, (1.0, 2.0, 3.0))[None]
    composed = np.asarray(geometry.compose_projection(proj))[0]
    expected = np.eye(4, dtype=np.float32)
    expected[:3, :4] = proj[0, 1, :3, :3] @ proj[0, 0, :3, :4]
    np.testing.assert_allclose(composed, expected, rtol=1e-6)


def test_identity_warp_returns_input():
    rng = np.random.default_rng(0)
    features = rng.normal(size=(2, 12, 16, 5)).astype(np.float32)
    proj = geometry.compose_projection(np.stack([_camera(50.0, 8.0, 6.0)] * 2))
    depth = np.broadcast_to(np.linspace(400, 900, 4, dtype=np.float32)[None, :, None, None],
                            (2, 4, 12, 16))
    warped = np.asarray(geometry.warp_features(features, proj, proj, depth))
    assert warped.shape == (2, 4, 12, 16, 5)
    for d in range(4):
        np.testing.assert_allclose(warped[:, d], features, atol=1e-4)


def test_fronto_parallel_plane_translation_shifts_by_disparity():
    """Source camera moved by t along x: a plane at depth d moves by f * t / d pixels."""
    focal, depth, baseline = 50.0, 500.0, 20.0  # shift = 2 px
    height, width = 10, 14
    xs = np.arange(width, dtype=np.float32)
    # A feature map linear in x: bilinear sampling reproduces the shift exactly.
    features = np.broadcast_to((xs * 3.0 + 1.0)[None, None, :, None], (1, height, width, 1)).copy()
    ref = geometry.compose_projection(_camera(focal, 7.0, 5.0)[None])
    src = geometry.compose_projection(_camera(focal, 7.0, 5.0, (-baseline, 0.0, 0.0))[None])
    hyp = np.full((1, 1, height, width), depth, np.float32)
    warped = np.asarray(geometry.warp_features(features, src, ref, hyp))[0, 0, :, :, 0]
    shift = -focal * baseline / depth  # x_src = x_ref - 2
    expected = np.where((xs + shift >= 0), (xs + shift) * 3.0 + 1.0, 0.0)
    np.testing.assert_allclose(warped, np.broadcast_to(expected, (height, width)), atol=1e-3)
    # Points behind the source camera sample zero.
    behind = geometry.compose_projection(_camera(focal, 7.0, 5.0, (0.0, 0.0, -2 * depth))[None])
    assert np.all(np.asarray(geometry.warp_features(features, behind, ref, hyp)) == 0)


def test_bilinear_sample_hand_computed_and_border_rule():
    image = np.arange(12, dtype=np.float32).reshape(1, 3, 4, 1)  # value = 4y + x
    x = np.array([[1.25, -0.5, 3.5, 0.0]], np.float32)
    y = np.array([[0.5, 1.0, 2.0, -1.0]], np.float32)
    out = np.asarray(geometry.bilinear_sample(image, x, y))[0, :, 0]
    assert out[0] == pytest.approx(4 * 0.5 + 1.25)
    assert out[1] == pytest.approx(0.5 * (4 * 1 + 0))  # left corner outside contributes 0
    assert out[2] == pytest.approx(0.5 * (4 * 2 + 3))  # right corner outside contributes 0
    assert out[3] == 0.0  # y = -1: both rows outside


def _torch_linear_resize_reference(values, out_size):
    """PyTorch's align_corners=False 1D linear resize, written out with Python floats."""
    in_size = len(values)
    out = []
    for dst in range(out_size):
        src = max((dst + 0.5) * in_size / out_size - 0.5, 0.0)
        lo = min(int(np.floor(src)), in_size - 1)
        hi = min(lo + 1, in_size - 1)
        lam = src - lo
        out.append((1 - lam) * values[lo] + lam * values[hi])
    return np.array(out)


@pytest.mark.parametrize("in_size,out_size", [(4, 16), (6, 12), (8, 4), (5, 5), (7, 3)])
def test_resize_matches_pytorch_rule(in_size, out_size):
    values = np.random.default_rng(in_size).normal(size=in_size).astype(np.float32)
    x = values[None, :, None]
    ours = np.asarray(geometry.resize_bilinear(x, out_size, 1, spatial_axes=(1, 2)))[0, :, 0]
    np.testing.assert_allclose(ours, _torch_linear_resize_reference(values, out_size), atol=1e-6)


def test_uniform_hypotheses_span_the_range():
    depth_values = np.arange(425.0, 425.0 + 2.5 * 192, 2.5, dtype=np.float32)[None]
    hyp = np.asarray(geometry.uniform_depth_hypotheses(depth_values, 48, 4, 6))
    assert hyp.shape == (1, 48, 4, 6)
    np.testing.assert_allclose(hyp[0, :, 0, 0], np.linspace(depth_values[0, 0], depth_values[0, -1], 48),
                               rtol=1e-6)
    assert float(geometry.base_depth_interval(depth_values)[0]) == pytest.approx(
        (depth_values[0, -1] - depth_values[0, 0]) / 192)


def test_refined_hypotheses_centre_on_previous_depth_and_downsample_by_mean():
    prev = np.full((1, 4, 6), 600.0, np.float32)
    prev[0, 1, 2] = 700.0
    interval = np.array([2.0], np.float32)
    hyp = np.asarray(geometry.refined_depth_hypotheses(prev, 32, interval, (16, 24), (16, 24)))
    assert hyp.shape == (1, 32, 16, 24)
    # far from the bump: 600 -/+ 32/2 * 2 in 32 steps, not clamped
    np.testing.assert_allclose(hyp[0, :, 15, 0], np.linspace(568.0, 632.0, 32), rtol=1e-6)
    half = np.asarray(geometry.refined_depth_hypotheses(prev, 32, interval, (16, 24), (8, 12)))
    expected = hyp.reshape(1, 32, 8, 2, 12, 2).mean(axis=(3, 5))  # trilinear 2x down = 2x2 mean
    np.testing.assert_allclose(half, expected, rtol=1e-6)
    # the previous depth is gradient-stopped
    grad = jax.grad(lambda p: geometry.refined_depth_hypotheses(p, 8, interval, (16, 24), (16, 24)).sum())(
        jnp.asarray(prev))
    assert np.all(np.asarray(grad) == 0)
