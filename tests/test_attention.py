"""AMT pieces: linear attention, the sine encoding, the intra/inter layer combos."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from ctmvs_jax.attention import AMTStage, linear_attention, sine_position_encoding


def test_linear_attention_equals_its_definition():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(2, 5, 3, 4)).astype(np.float32)
    k = rng.normal(size=(2, 7, 3, 4)).astype(np.float32)
    v = rng.normal(size=(2, 7, 3, 4)).astype(np.float32)
    phi = lambda t: np.where(t > 0, t + 1, np.exp(t))  # elu + 1
    expected = np.zeros_like(q)
    for b in range(2):
        for h in range(3):
            fq, fk = phi(q[b, :, h]), phi(k[b, :, h])  # [L, D], [S, D]
            weights = fq @ fk.T  # [L, S]
            expected[b, :, h] = (weights @ v[b, :, h]) / (weights.sum(1, keepdims=True) + 1e-6)
    np.testing.assert_allclose(linear_attention(q, k, v), expected, rtol=1e-5, atol=1e-6)


def test_sine_position_encoding_layout():
    pe = np.asarray(sine_position_encoding(32, 5, 7))
    assert pe.shape == (5, 7, 32)
    div = np.exp(np.arange(0, 16, 2) * (-math.log(10000.0) / 16))
    y, x = 3, 4  # zero-based -> counted from 1
    np.testing.assert_allclose(pe[y, x, 0::4], np.sin((x + 1) * div), rtol=1e-5)
    np.testing.assert_allclose(pe[y, x, 1::4], np.cos((x + 1) * div), rtol=1e-5)
    np.testing.assert_allclose(pe[y, x, 2::4], np.sin((y + 1) * div), rtol=1e-5)
    np.testing.assert_allclose(pe[y, x, 3::4], np.cos((y + 1) * div), rtol=1e-5)


def test_reference_view_gets_intra_attention_only():
    module = AMTStage(("self", "cross", "cross"), embed_dim=16, num_heads=4, patch_size=2)
    rng = np.random.default_rng(1)
    features = jnp.asarray(rng.normal(size=(1, 3, 8, 12, 6)), jnp.float32)
    variables = module.init(jax.random.PRNGKey(0), features)
    out = module.apply(variables, features)
    assert out.shape == (1, 3, 4, 6, 16)
    changed = features.at[:, 1:].set(jnp.asarray(rng.normal(size=(1, 2, 8, 12, 6)), jnp.float32))
    out_changed = module.apply(variables, changed)
    np.testing.assert_allclose(out_changed[:, 0], out[:, 0], atol=1e-6)  # reference unaffected
    assert np.abs(np.asarray(out_changed[:, 1:] - out[:, 1:])).max() > 1e-3
    # a source view's output depends on the reference (inter-attention)
    ref_changed = features.at[:, 0].multiply(2.0)
    assert np.abs(np.asarray(module.apply(variables, ref_changed)[:, 1] - out[:, 1])).max() > 1e-3
