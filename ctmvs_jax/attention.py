"""The adaptive matching-aware transformer (AMT): linear attention, encoder layers, patch
embedding with the sine position encoding, and the per-stage intra/inter attention combos.

Tokens are ``[V, L, E]`` (``L = h * w`` row-major over the token grid, ``E`` the embed width).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from ctmvs_jax.geometry import resize_bilinear
from ctmvs_jax.layers import Conv, torch_default_bias_init

LINEAR_ATTENTION_EPS = 1e-6


def sine_position_encoding(channels: int, height: int, width: int) -> jax.Array:
    """LoFTR's 2D sine encoding (``temp_bug_fix=True``), ``[height, width, channels]``.

    ``div = exp(arange(0, C/2, 2) * -log(1e4) / (C/2))``; channels ``0::4`` sin(x div), ``1::4``
    cos(x div), ``2::4`` sin(y div), ``3::4`` cos(y div), with x and y counted from 1.
    """
    div = jnp.exp(jnp.arange(0, channels // 2, 2, dtype=jnp.float32)
                  * (-math.log(10000.0) / (channels // 2)))
    ys = jnp.arange(1, height + 1, dtype=jnp.float32)[:, None, None]
    xs = jnp.arange(1, width + 1, dtype=jnp.float32)[None, :, None]
    shape = (height, width, div.shape[0])
    parts = [jnp.broadcast_to(jnp.sin(xs * div), shape), jnp.broadcast_to(jnp.cos(xs * div), shape),
             jnp.broadcast_to(jnp.sin(ys * div), shape), jnp.broadcast_to(jnp.cos(ys * div), shape)]
    return jnp.stack(parts, axis=-1).reshape(height, width, channels)  # channel = 4 * j + part


def linear_attention(queries: jax.Array, keys: jax.Array, values: jax.Array) -> jax.Array:
    """Linear attention ``phi(Q) (phi(K)^T V)`` with ``phi = elu + 1`` (Katharopoulos et al.).

    Args:
      queries: ``[B, L, H, D]``; keys, values: ``[B, S, H, D]``.
    Returns:
      ``[B, L, H, D]``: ``sum_s phi(q) . phi(k_s) v_s / (phi(q) . sum_s phi(k_s) + 1e-6)``.
      (The official code divides ``v`` by ``S`` and multiplies the result by ``S``; that cancels.)
    """
    q = jax.nn.elu(queries) + 1
    k = jax.nn.elu(keys) + 1
    length = values.shape[1]
    v = values / length
    kv = jnp.einsum("bshd,bshv->bhdv", k, v)
    normaliser = 1.0 / (jnp.einsum("blhd,bhd->blh", q, k.sum(axis=1)) + LINEAR_ATTENTION_EPS)
    return jnp.einsum("blhd,bhdv,blh->blhv", q, kv, normaliser) * length


class LinearAttention(nn.Module):
    """Multi-head linear attention with query/key/value/out projections.

    ``__call__(x [B, L, E], source [B, S, E]) -> [B, L, E]``; channel ``e = head * (E/H) + d``.
    """

    embed_dim: int
    num_heads: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, source: jax.Array) -> jax.Array:
        batch, length, _ = x.shape
        head_dim = self.embed_dim // self.num_heads
        # Official AMT._reset_parameters: xavier on the weights, torch's default on the biases.
        def dense(name, fan_in=self.embed_dim):
            return nn.Dense(self.embed_dim, dtype=self.dtype, name=name,
                            kernel_init=nn.initializers.xavier_uniform(),
                            bias_init=torch_default_bias_init(fan_in))

        q = dense("query_projection", x.shape[-1])(x).reshape(batch, length, self.num_heads, head_dim)
        k = dense("key_projection", source.shape[-1])(source).reshape(batch, source.shape[1], self.num_heads, head_dim)
        v = dense("value_projection", source.shape[-1])(source).reshape(batch, source.shape[1], self.num_heads, head_dim)
        message = linear_attention(q, k, v).reshape(batch, length, self.embed_dim)
        return dense("out_projection")(message)


class EncoderLayer(nn.Module):
    """``x = LN1(x + attn(x, source)); out = LN2(x + MLP(x))`` (MLP: E -> ffn*E -> E, ReLU)."""

    embed_dim: int
    num_heads: int
    ffn_ratio: int = 2
    layer_norm_eps: float = 1e-5
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, source: jax.Array) -> jax.Array:
        x = x + LinearAttention(self.embed_dim, self.num_heads, self.dtype, name="attention")(x, source)
        x = nn.LayerNorm(self.layer_norm_eps, dtype=self.dtype, name="norm1")(x)
        xavier = nn.initializers.xavier_uniform()
        hidden = self.ffn_ratio * self.embed_dim
        y = nn.Dense(hidden, dtype=self.dtype, kernel_init=xavier,
                     bias_init=torch_default_bias_init(x.shape[-1]), name="linear1")(x)
        y = nn.Dense(self.embed_dim, dtype=self.dtype, kernel_init=xavier,
                     bias_init=torch_default_bias_init(hidden), name="linear2")(nn.relu(y))
        return nn.LayerNorm(self.layer_norm_eps, dtype=self.dtype, name="norm2")(x + y)


class PatchEmbed(nn.Module):
    """``Conv2d(kernel = stride = patch)`` -> + sine encoding -> tokens -> LayerNorm.

    ``__call__(features [V, h, w, C]) -> (tokens [V, (h/p)(w/p), E], (h/p, w/p))``.
    """

    embed_dim: int
    patch_size: int
    layer_norm_eps: float = 1e-5
    dtype: Any = jnp.float32
    ops: Any = None  # op forms of the convolutions (ctmvs_jax.op_forms); None: "auto"

    @nn.compact
    def __call__(self, features: jax.Array):
        p = self.patch_size
        x = Conv(self.embed_dim, (p, p), strides=p, padding=((0, 0), (0, 0)), dtype=self.dtype,
                 kernel_init=nn.initializers.xavier_uniform(), ops=self.ops, name="proj")(features)
        views, height, width, _ = x.shape
        x = x + sine_position_encoding(self.embed_dim, height, width).astype(x.dtype)
        tokens = x.reshape(views, height * width, self.embed_dim)
        return nn.LayerNorm(self.layer_norm_eps, dtype=self.dtype, name="norm")(tokens), (height, width)


class AMTStage(nn.Module):
    """One stage of AMT: patch embedding and a combo of intra ("self") / inter ("cross") layers.

    The reference view (index 0) runs only the self layers. Every source view runs all layers in
    order; a cross layer attends to the reference's output of the *first* self layer.
    ``__call__(features [B, V, h, w, C]) -> [B, V, h/p, w/p, E]``; the reference's result is the
    output of its last self layer.
    """

    layer_kinds: Sequence[str]
    embed_dim: int
    num_heads: int
    patch_size: int
    ffn_ratio: int = 2
    layer_norm_eps: float = 1e-5
    dtype: Any = jnp.float32
    ops: Any = None  # op forms of the convolutions (ctmvs_jax.op_forms); None: "auto"

    @nn.compact
    def __call__(self, features: jax.Array) -> jax.Array:
        batch, views = features.shape[:2]
        tokens, (height, width) = PatchEmbed(self.embed_dim, self.patch_size, self.layer_norm_eps,
                                             self.dtype, self.ops, name="PatchEmbed")(
            features.reshape(batch * views, *features.shape[2:]))
        tokens = tokens.reshape(batch, views, height * width, self.embed_dim)
        layers = [EncoderLayer(self.embed_dim, self.num_heads, self.ffn_ratio, self.layer_norm_eps,
                               self.dtype, name=f"layers_{i}") for i in range(len(self.layer_kinds))]
        # Rows [0, B) of ``x`` are the reference views, rows [B, B*V) the source views (view-major
        # after the reference). A self layer runs on all rows at once: attention, LayerNorm and
        # MLP act per sequence, so it is the official's two calls (ref, then src) in one.
        x = jnp.concatenate([tokens[:, 0], jnp.moveaxis(tokens[:, 1:], 0, 1).reshape(
            (views - 1) * batch, height * width, self.embed_dim)])
        first_self_ref = None  # the reference's first self-layer output, once per source row
        for layer, kind in zip(layers, self.layer_kinds):
            if kind == "self":
                x = layer(x, x)
                if first_self_ref is None:
                    first_self_ref = jnp.tile(x[:batch], (views - 1, 1, 1))
            else:  # source rows attend to the reference's first self-layer output
                x = x.at[batch:].set(layer(x[batch:], first_self_ref))
        out = jnp.moveaxis(x.reshape(views, batch, height * width, self.embed_dim), 0, 1)
        return out.reshape(batch, views, height, width, self.embed_dim)


class AMT(nn.Module):
    """The full AMT over the three FPN stages.

    Stage 1's transformer output replaces the stage-1 features. Stages 2/3:
    ``smooth(upsample_bilinear(dim_reduction(amt_out)) + features)`` with a bias-free 1x1
    ``dim_reduction`` (E -> C_s) and a bias-free 3x3 ``smooth`` (C_s -> C_s).

    ``__call__([stage1 [B, V, h1, w1, C1], stage2, stage3]) -> same shapes``.
    """

    layer_kinds: Sequence[Sequence[str]]
    patch_sizes: Sequence[int]
    embed_dim: int = 32
    num_heads: int = 8
    ffn_ratio: int = 2
    layer_norm_eps: float = 1e-5
    dtype: Any = jnp.float32
    ops: Any = None  # op forms of the convolutions (ctmvs_jax.op_forms); None: "auto"

    @nn.compact
    def __call__(self, stage_features: Sequence[jax.Array]) -> list[jax.Array]:
        outputs = []
        for stage, features in enumerate(stage_features):
            amt_out = AMTStage(self.layer_kinds[stage], self.embed_dim, self.num_heads,
                               self.patch_sizes[stage], self.ffn_ratio, self.layer_norm_eps,
                               self.dtype, self.ops, name=f"AMT{stage + 1}")(features)
            if stage == 0:
                if amt_out.shape[-1] != features.shape[-1]:
                    raise ValueError(
                        f"AMT stage 1 output has {amt_out.shape[-1]} channels but the stage-1 "
                        f"features have {features.shape[-1]}: attention_embed_dim must equal "
                        f"4 * feature_base_channels")
                outputs.append(amt_out)
                continue
            batch, views, height, width, channels = features.shape
            # dim_reduction_* / smooth_* sit outside the official AMT module, so they keep
            # torch's default init (Conv's default), not AMT._reset_parameters' xavier.
            reduced = Conv(channels, (1, 1), use_bias=False, dtype=self.dtype, ops=self.ops,
                           name=f"dim_reduction_{stage}")(amt_out.reshape(batch * views, *amt_out.shape[2:]))
            upsampled = resize_bilinear(reduced, height, width, spatial_axes=(1, 2))
            merged = upsampled + features.reshape(batch * views, height, width, channels)
            smoothed = Conv(channels, (3, 3), use_bias=False, dtype=self.dtype, ops=self.ops,
                            name=f"smooth_{stage}")(merged)
            outputs.append(smoothed.reshape(batch, views, height, width, channels))
        return outputs
