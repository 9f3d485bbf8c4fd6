"""The 3D U-Net: output shape, the dead input branch exists at init, and rematerialisation
(``remat=True``, the ``remat_cost_regularizer`` option) changes neither values, gradients nor
BatchNorm statistics."""

import jax
import jax.numpy as jnp
import numpy as np

from ctmvs_jax.unet3d import CostRegNet


def _run(remat: bool, cost, variables=None):
    model = CostRegNet(base_channels=4, use_dfga_branch=True, dead_channels=3, remat=remat)
    if variables is None:
        variables = model.init(jax.random.PRNGKey(0), cost, False)

    def loss(params, cost):
        logits, updates = model.apply({"params": params, "batch_stats": variables["batch_stats"]},
                                      cost, True, mutable=["batch_stats"])
        return jnp.sum(jnp.sin(logits)), (logits, updates["batch_stats"])

    grad_fn = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))
    (_, (logits, stats)), grads = grad_fn(variables["params"], cost)
    return variables, logits, stats, grads


def test_remat_matches_the_plain_unet_in_values_gradients_and_statistics():
    cost = jax.random.normal(jax.random.PRNGKey(1), (2, 8, 16, 24, 5))
    variables, logits, stats, grads = _run(False, cost)
    assert logits.shape == (2, 8, 16, 24)
    assert "conv0_0" in variables["params"] and "conv0_12" in variables["params"]
    assert variables["params"]["conv0_0"]["conv"]["kernel"].shape[-2] == 3  # the dead branch
    _, logits_r, stats_r, grads_r = _run(True, cost, variables)
    np.testing.assert_allclose(logits_r, logits, rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree.leaves(grads_r), jax.tree.leaves(grads)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * float(np.abs(b).max()) + 1e-7)
    for a, b in zip(jax.tree.leaves(stats_r), jax.tree.leaves(stats)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert any(float(np.abs(g).max()) > 0 for g in jax.tree.leaves(grads[0]))
