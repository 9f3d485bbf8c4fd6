"""Rematerialisation in training (the ``remat_feature_heads`` and ``remat_view_costs`` options,
on by default): recomputing FeatureNet's deformable heads and each source view's cost term in the
backward pass changes neither values, gradients nor BatchNorm statistics."""

import jax
import jax.numpy as jnp
import numpy as np

from ctmvs_jax.cost_volume import DepthNet
from ctmvs_jax.feature_net import FeatureNet
from ctmvs_jax.geometry import uniform_depth_hypotheses


def _train_grads(module, variables, *args):
    """Loss, train-mode outputs, updated batch stats and gradients w.r.t. params and ``args``."""

    def loss(params, *inputs):
        outputs, updates = module.apply({"params": params, "batch_stats": variables["batch_stats"]},
                                        *inputs, mutable=["batch_stats"])
        leaves = jax.tree.leaves(outputs)
        return sum(jnp.sum(jnp.sin(leaf)) for leaf in leaves), (outputs, updates["batch_stats"])

    argnums = tuple(range(len(args) + 1))
    grad_fn = jax.jit(jax.value_and_grad(loss, argnums=argnums, has_aux=True))
    (_, (outputs, stats)), grads = grad_fn(variables["params"], *args)
    return outputs, stats, grads


def _assert_same(a_tree, b_tree, rtol=1e-5):
    a_leaves, b_leaves = jax.tree.leaves(a_tree), jax.tree.leaves(b_tree)
    assert len(a_leaves) == len(b_leaves) > 0
    for a, b in zip(a_leaves, b_leaves):
        scale = float(np.abs(b).max()) + 1e-12
        np.testing.assert_allclose(a, b, rtol=rtol, atol=1e-5 * scale)


def test_feature_heads_remat_matches_plain():
    images = jax.random.uniform(jax.random.PRNGKey(0), (3, 32, 40, 3))  # 3 views, one group each
    # base_channels 2 (heads 8 wide, not 32): the remat wrapper is the same, and the deformable
    # backward's corner sums unroll one term per channel (this test alone: 97 -> 79 s, AVX2).
    plain = FeatureNet(base_channels=2, remat_heads=False)
    remat = FeatureNet(base_channels=2, remat_heads=True)
    variables = plain.init(jax.random.PRNGKey(1), images, True, 3)
    assert jax.tree.structure(variables) == jax.tree.structure(
        remat.init(jax.random.PRNGKey(1), images, True, 3))  # same parameter names
    out_p, stats_p, grads_p = _train_grads(_Bound(plain), variables, images)
    out_r, stats_r, grads_r = _train_grads(_Bound(remat), variables, images)
    _assert_same(out_r, out_p)
    _assert_same(stats_r, stats_p)
    _assert_same(grads_r, grads_p, rtol=1e-4)
    assert any(float(np.abs(g).max()) > 0 for g in jax.tree.leaves(grads_p[0]))


class _Bound:
    """``apply(variables, images)`` of a FeatureNet in train mode with 3 view groups."""

    def __init__(self, module):
        self.module = module

    def apply(self, variables, images, mutable):
        return self.module.apply(variables, images, True, 3, mutable=mutable)


def test_view_cost_remat_matches_plain():
    views, height, width, channels, depths = 4, 8, 10, 6, 8
    features = jax.random.normal(jax.random.PRNGKey(3), (1, views, height, width, channels))
    angles = 0.05 * jnp.arange(views)
    proj = jnp.tile(jnp.eye(4), (1, views, 1, 1))
    proj = proj.at[0, :, 0, 3].set(-3.0 * jnp.arange(views))  # baseline along x
    proj = proj.at[0, :, 0, 2].set(angles)
    intrinsic = jnp.array([[12.0, 0, width / 2, 0], [0, 12.0, height / 2, 0], [0, 0, 1, 0],
                           [0, 0, 0, 1]])
    proj = jnp.einsum("ij,bvjk->bvik", intrinsic, proj)
    hypotheses = uniform_depth_hypotheses(jnp.linspace(20.0, 60.0, 16)[None], depths, height,
                                          width)
    results = []
    for remat in (False, True):
        module = DepthNet(remat_view_costs=remat)
        variables = module.init(jax.random.PRNGKey(2), 0, features, proj, hypotheses, None, True)

        def loss(params, features):
            (raw, _), updates = module.apply(
                {"params": params, "batch_stats": variables["batch_stats"]}, 0, features, proj,
                hypotheses, None, True, mutable=["batch_stats"])
            return jnp.sum(jnp.sin(raw)), (raw, updates["batch_stats"])

        (_, aux), grads = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))(
            variables["params"], features)
        results.append((aux, grads))
    (aux_p, grads_p), (aux_r, grads_r) = results
    _assert_same(aux_r, aux_p)
    _assert_same(grads_r, grads_p, rtol=1e-4)
    assert float(np.abs(grads_p[1]).max()) > 0
