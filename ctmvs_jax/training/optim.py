"""The paper's optimiser and schedule, and the parameters it leaves alone.

- :func:`learning_rate_schedule`: the official ``WarmupMultiStepLR`` (linear warm-up from 1/3
  over 500 iterations, x0.5 after the milestone epochs), per iteration.
- :func:`make_optimizer`: Adam (0.9, 0.999) with coupled L2 weight decay (``torch.optim.Adam
  (weight_decay=...)``); frozen parameters get no update, no decay and no optimiser state, as
  torch's Adam skips ``grad=None``.
- :func:`unused_parameters`: the parameters a training forward never uses (the official dead
  branches), found from the model's structure: the ones to freeze.
"""

from __future__ import annotations

from typing import Iterable, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax.traverse_util import flatten_dict, unflatten_dict

from ctmvs_jax.config import OptimConfig
from ctmvs_jax.model import CTMVSNet

ADAM_EPS = 1e-8  # torch.optim.Adam's default

__all__ = ["ADAM_EPS", "learning_rate_schedule", "make_optimizer", "unused_parameters",
           "shape_spec"]


def learning_rate_schedule(config: OptimConfig, steps_per_epoch: int) -> optax.Schedule:
    """The official ``WarmupMultiStepLR``, evaluated per iteration ``t`` (0-based):

    ``lr(t) = lr * w(t) * gamma ** #{m : t >= m * steps_per_epoch}`` with the linear warm-up
    ``w(t) = factor * (1 - t / T) + t / T`` for ``t < T = warmup_iters``, else 1. Iteration 0
    therefore trains at ``lr * factor`` (1e-3 / 3), and the rate halves at the first iteration of
    each milestone epoch (epochs counted from 0: "after epoch 6" = from iteration 6 x len).
    """
    if steps_per_epoch < 1:
        raise ValueError(f"learning_rate_schedule: steps_per_epoch must be >= 1, got "
                         f"{steps_per_epoch}")
    boundaries = jnp.asarray([m * steps_per_epoch for m in config.lr_milestones] or [np.inf],
                             jnp.float32)
    warmup_iters = config.warmup_iters

    def schedule(step):
        step = jnp.asarray(step, jnp.float32)
        if warmup_iters > 0:
            alpha = step / warmup_iters
            warmup = jnp.where(step < warmup_iters,
                               config.warmup_factor * (1.0 - alpha) + alpha, 1.0)
        else:
            warmup = 1.0
        decay = config.lr_gamma ** jnp.sum(step >= boundaries)
        return config.lr * warmup * decay

    return schedule


def make_optimizer(config: OptimConfig, steps_per_epoch: int,
                   frozen: Iterable[tuple[str, ...]] = ()) -> optax.GradientTransformation:
    """Adam with coupled L2 decay, as ``torch.optim.Adam(lr, betas, weight_decay)``:
    ``g <- g + wd * p`` before the moments, then the bias-corrected Adam step scaled by
    :func:`learning_rate_schedule`.

    Args:
      config: lr, schedule, weight_decay, adam_b1 / adam_b2.
      steps_per_epoch: iterations per epoch (milestones are in epochs).
      frozen: params paths (tuples of keys under ``params``) that get no update at all.
    """
    adam = optax.chain(
        optax.add_decayed_weights(config.weight_decay),
        optax.scale_by_adam(b1=config.adam_b1, b2=config.adam_b2, eps=ADAM_EPS),
        optax.scale_by_learning_rate(learning_rate_schedule(config, steps_per_epoch)),
    )
    frozen = frozenset(frozen)
    if not frozen:
        return adam

    def labels(params):
        flat = flatten_dict(params)
        return unflatten_dict({p: "frozen" if p in frozen else "train" for p in flat})

    return optax.multi_transform({"train": adam, "frozen": optax.set_to_zero()}, labels)


def shape_spec(x) -> jax.ShapeDtypeStruct:
    """The shape and dtype of an array-like (for abstract evaluation and orbax restores)."""
    return jax.ShapeDtypeStruct(np.shape(x), jnp.result_type(x))


def unused_parameters(model: CTMVSNet, variables: Mapping, images, proj_matrices,
                      depth_values) -> frozenset[tuple[str, ...]]:
    """Parameters that a training forward never touches (paths under ``params``).

    Found from the model's structure: the modules a train-mode ``apply`` calls are recorded with
    ``nn.intercept_methods`` (abstractly, under ``jax.eval_shape``: nothing is computed); a
    parameter whose module is never called gets no gradient. For CT-MVSNet these are the unused
    ``conv0_*`` input branch of each 3D U-Net (conv kernel and BN scale / bias).

    Args:
      variables: ``{"params", "batch_stats"}`` (arrays or shape specs).
      images / proj_matrices / depth_values: example inputs ``[B, N, 3, H, W]``,
        ``{stage: [B, N, 2, 4, 4]}``, ``[B, D]``.
    """
    called = set()

    def record(next_fun, args, kwargs, context):
        called.add(tuple(context.module.path))
        return next_fun(*args, **kwargs)

    def forward(variables, images, proj_matrices, depth_values):
        with nn.intercept_methods(record):
            return model.apply(variables, images, proj_matrices, depth_values, train=True,
                               mutable=["batch_stats"])

    specs = jax.tree.map(shape_spec, (variables, images, proj_matrices, depth_values))
    jax.eval_shape(forward, *specs)
    return frozenset(p for p in flatten_dict(variables["params"]) if p[:-1] not in called)
