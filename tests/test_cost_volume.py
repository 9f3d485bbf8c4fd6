"""The per-view weighted cost volume against a hand computation (no fixture needed)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ctmvs_jax.cost_volume import DepthNet

FOCAL, HEIGHT, WIDTH, CHANNELS = 12.0, 4, 16, 3
BASELINES = (0.0, 10.0, 20.0)  # reference, then two sources along +x
DEPTHS = (20.0, 30.0, 60.0, 120.0)  # every disparity FOCAL * b / d is a whole pixel


def _proj() -> np.ndarray:
    """Composed projections ``[1, V, 4, 4]``: ``K @ [I | -b e_x]``."""
    k = np.array([[FOCAL, 0, WIDTH / 2, 0], [0, FOCAL, HEIGHT / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    proj = []
    for b in BASELINES:
        extrinsic = np.eye(4)
        extrinsic[0, 3] = -b
        proj.append(k @ extrinsic)
    return np.asarray(proj, np.float32)[None]


def _hand_cost(features: np.ndarray, weight: float) -> np.ndarray:
    """``sum_i (w + 1) (ref - warped_i)^2 / (N - 1)`` with the warp done by pixel shifts:
    a source pixel ``u - FOCAL * b / d`` (zero outside the image)."""
    ref = features[0]
    cost = np.zeros((len(DEPTHS), HEIGHT, WIDTH, CHANNELS))
    for src, b in zip(features[1:], BASELINES[1:]):
        for di, d in enumerate(DEPTHS):
            shift = int(round(FOCAL * b / d))
            warped = np.zeros_like(src)
            warped[:, shift:] = src[:, :WIDTH - shift]
            cost[di] += (weight + 1.0) * (ref - warped) ** 2
    return cost / (len(BASELINES) - 1)


@pytest.mark.parametrize("weight", [0.0, 0.5])
def test_view_cost_with_a_constant_weight_net_is_the_hand_formula(weight):
    rng = np.random.default_rng(0)
    features = rng.normal(size=(len(BASELINES), HEIGHT, WIDTH, CHANNELS)).astype(np.float32)
    proj = _proj()
    hypotheses = np.broadcast_to(np.asarray(DEPTHS, np.float32)[None, :, None, None],
                                 (1, len(DEPTHS), HEIGHT, WIDTH))
    module = DepthNet()
    args = (0, jnp.asarray(features[None]), jnp.asarray(proj), jnp.asarray(hypotheses), None, False)
    variables = module.init(jax.random.PRNGKey(0), *args)
    params = jax.tree_util.tree_map(np.asarray, variables["params"])
    stats = jax.tree_util.tree_map(np.asarray, variables["batch_stats"])
    # Force the weight net's output to `weight`: the last block's conv is zero, its BatchNorm
    # (inference statistics mean 0, var 1, scale 1) adds `weight`, the ReLU keeps it (>= 0).
    last = params["weight_net_0"]["w_net_1"]
    last["conv"]["kernel"] = np.zeros_like(last["conv"]["kernel"])
    last["bn"]["scale"] = np.ones_like(last["bn"]["scale"])
    last["bn"]["bias"] = np.full_like(last["bn"]["bias"], weight)
    bn_stats = stats["weight_net_0"]["w_net_1"]["bn"]
    bn_stats["mean"], bn_stats["var"] = np.zeros_like(bn_stats["mean"]), np.ones_like(bn_stats["var"])
    raw_cost, _ = module.apply({"params": params, "batch_stats": stats}, *args)
    expected = _hand_cost(features.astype(np.float64), weight)
    assert np.abs(expected).max() > 1.0
    np.testing.assert_allclose(np.asarray(raw_cost)[0], expected, rtol=1e-4, atol=1e-4)
