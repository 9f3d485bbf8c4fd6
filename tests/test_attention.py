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


def test_stage3_cross_layer_reads_the_reference_after_layers_0():
    """("self", "self", "cross") built by hand from the stage's own submodules: the source views'
    cross layer attends to the reference's output of the *first* self layer (``layers_0``), not
    of the last one (the official AMT's ``feat0`` after layer 0)."""
    from ctmvs_jax.attention import EncoderLayer, PatchEmbed

    kinds = ("self", "self", "cross")
    embed, heads, patch = 16, 4, 2
    module = AMTStage(kinds, embed_dim=embed, num_heads=heads, patch_size=patch)
    rng = np.random.default_rng(3)
    batch, views = 1, 3
    features = jnp.asarray(rng.normal(size=(batch, views, 8, 12, 6)), jnp.float32)
    params = module.init(jax.random.PRNGKey(4), features)["params"]
    out = np.asarray(module.apply({"params": params}, features))

    tokens, (h, w) = PatchEmbed(embed, patch).apply({"params": params["PatchEmbed"]},
                                                    features.reshape(batch * views, 8, 12, 6))
    tokens = tokens.reshape(batch, views, h * w, embed)

    def layer(i, x, source):
        return EncoderLayer(embed, heads).apply({"params": params[f"layers_{i}"]}, x, source)

    ref = tokens[:, 0]
    ref_0 = layer(0, ref, ref)
    ref_1 = layer(1, ref_0, ref_0)
    for v in range(1, views):
        src = tokens[:, v]
        src = layer(0, src, src)
        src = layer(1, src, src)
        expected = layer(2, src, ref_0)
        wrong = layer(2, src, ref_1)  # what reading the reference after the last self layer gives
        np.testing.assert_allclose(out[:, v].reshape(batch, h * w, embed), expected,
                                   rtol=1e-5, atol=1e-5)
        assert np.abs(np.asarray(expected - wrong)).max() > 1e-2  # the test can tell them apart
    np.testing.assert_allclose(out[:, 0].reshape(batch, h * w, embed), ref_1, rtol=1e-5, atol=1e-5)
