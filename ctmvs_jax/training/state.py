"""The train state and its placement on the devices.

- :class:`TrainState`: step, params, batch_stats, optimiser state, skipped-step count (a pytree;
  the optimiser itself is passed to :meth:`TrainState.apply_gradients`). The model is
  deterministic and the data order is a function of ``train.seed`` and the data position stored
  in each checkpoint, so the state holds no RNG key (checkpoints of earlier versions that carry
  one still restore: :mod:`.checkpoints`).
- :func:`replicate`: copy a tree to every local device as the ``pmap(axis_name=AXIS)`` steps
  lay out their outputs.
"""

from __future__ import annotations

import functools
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

#: The ``pmap`` axis of the data-parallel steps (BatchNorm statistics and gradients are averaged
#: over it).
AXIS = "batch"

__all__ = ["AXIS", "TrainState", "create_train_state", "replicate", "unreplicate"]


class TrainState(struct.PyTreeNode):
    """Everything that changes during training.

    Attributes:
      step: updates applied (drives the schedule through the optimiser's count), int32 scalar.
      params, batch_stats: the model's variables.
      opt_state: the optimiser state.
      skipped_steps: iterations whose loss or gradient was not finite (state left untouched).
    """

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any
    skipped_steps: jax.Array

    @property
    def iteration(self):
        """Batches consumed: applied plus skipped steps."""
        return self.step + self.skipped_steps

    def apply_gradients(self, grads, tx: optax.GradientTransformation, batch_stats) -> "TrainState":
        updates, opt_state = tx.update(grads, self.opt_state, self.params)
        return self.replace(step=self.step + 1, params=optax.apply_updates(self.params, updates),
                            batch_stats=batch_stats, opt_state=opt_state)


def create_train_state(variables: Mapping, tx: optax.GradientTransformation) -> TrainState:
    """A fresh :class:`TrainState` at step 0 from ``{"params", "batch_stats"}``."""
    params = variables["params"]
    return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                      batch_stats=variables.get("batch_stats", {}), opt_state=tx.init(params),
                      skipped_steps=jnp.zeros((), jnp.int32))


@functools.partial(jax.pmap, axis_name=AXIS)
def _pmap_identity(tree):
    return tree


def replicate(tree):
    """Copy ``tree`` to every local device, leaves ``[local_devices, ...]``, laid out exactly as
    the outputs of the ``pmap(axis_name=AXIS)`` steps are (``flax.jax_utils.replicate`` uses
    another mesh axis name, which makes the first train step compile twice)."""
    count = jax.local_device_count()
    return _pmap_identity(jax.tree.map(
        lambda x: np.broadcast_to(np.asarray(x), (count,) + np.shape(x)), tree))


def unreplicate(tree):
    """The first device's copy of a replicated tree (leaves ``[devices, ...]`` -> ``[...]``)."""
    return jax.tree.map(lambda x: x[0], tree)
