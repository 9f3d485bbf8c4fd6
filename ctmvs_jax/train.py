"""Training: the train state, the pmapped train / eval steps with synchronised BatchNorm, the
paper's optimiser and schedule, checkpoints that resume exactly, and the training loop.

The pieces, in the style of the Flax ImageNet example:

- :class:`TrainState`: step, params, batch_stats, optimiser state, skipped-step count, RNG.
- :func:`learning_rate_schedule`: the official ``WarmupMultiStepLR`` (linear warm-up from 1/3
  over 500 iterations, x0.5 after the milestone epochs), per iteration.
- :func:`make_optimizer`: Adam (0.9, 0.999) with coupled L2 weight decay (``torch.optim.Adam
  (weight_decay=...)``); parameters a training forward never uses (the official dead branches)
  are frozen: no update, no decay, no optimiser state, as torch's Adam skips ``grad=None``.
- :func:`train_step` / :func:`eval_step`: run under ``jax.pmap(axis_name="batch")``; BatchNorm
  statistics are synchronised across devices by the model (``CTMVSNet(axis_name="batch")``), the
  gradients are ``lax.pmean``-ed; a step with a non-finite loss or gradient leaves the state
  untouched and is counted in ``skipped_steps``.
- :class:`Checkpoints`: orbax ``CheckpointManager`` (atomic saves; keeps the last ``k`` and the
  best by validation error); restores skip a corrupt latest checkpoint and reject one whose
  shapes do not fit the model.
- :func:`train_and_evaluate`: the loop (tqdm, TensorBoard, validation every epoch, resume of
  step, optimiser, schedule, RNG and data position).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from flax.jax_utils import unreplicate
from flax.traverse_util import flatten_dict, unflatten_dict

from ctmvs_jax.config import Config, CTMVSNetConfig, TrainConfig
from ctmvs_jax.convert import flax_path_to_official
from ctmvs_jax.losses import (STAGE_NAMES, LossWeights, batch_depth_metrics, cascade_loss,
                              depth_metrics)
from ctmvs_jax.model import CTMVSNet

logger = logging.getLogger(__name__)

AXIS = "batch"
ADAM_EPS = 1e-8  # torch.optim.Adam's default
BEST_METRIC = "val/stage3/abs_depth_error"
# Depth-error images are drawn from 0 to this many depth intervals.
ERROR_IMAGE_INTERVALS = 8.0

__all__ = [
    "AXIS", "TrainState", "learning_rate_schedule", "make_optimizer", "unused_parameters",
    "init_variables", "create_train_state", "replicate", "model_inputs", "compute_gradients",
    "train_step", "eval_step", "summarize_eval_sums", "StepFunctions", "build_step_functions",
    "loss_weights", "per_device_batch_size", "BatchSizeError", "Checkpoints",
    "CheckpointMismatchError", "restore_variables", "SummaryWriter", "depth_images",
    "maybe_initialize_distributed", "TrainingSetup", "setup_training", "evaluate",
    "train_and_evaluate",
]


# ----------------------------------------------------------------------------------------------
# Schedule and optimiser
# ----------------------------------------------------------------------------------------------

def learning_rate_schedule(config: TrainConfig, steps_per_epoch: int) -> optax.Schedule:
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


def make_optimizer(config: TrainConfig, steps_per_epoch: int,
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


# ----------------------------------------------------------------------------------------------
# State
# ----------------------------------------------------------------------------------------------

class TrainState(struct.PyTreeNode):
    """Everything that changes during training (a pytree; the optimiser itself is passed in).

    Attributes:
      step: updates applied (drives the schedule through the optimiser's count).
      params, batch_stats: the model's variables.
      opt_state: the optimiser state.
      skipped_steps: iterations whose loss or gradient was not finite (state left untouched).
      rng: ``uint32`` key data for stochastic parts (the model itself is deterministic).
    """

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any
    skipped_steps: jax.Array
    rng: jax.Array

    @property
    def iteration(self):
        """Batches consumed: applied plus skipped steps."""
        return self.step + self.skipped_steps

    def apply_gradients(self, grads, tx: optax.GradientTransformation, batch_stats) -> "TrainState":
        updates, opt_state = tx.update(grads, self.opt_state, self.params)
        return self.replace(step=self.step + 1, params=optax.apply_updates(self.params, updates),
                            batch_stats=batch_stats, opt_state=opt_state)


def create_train_state(variables: Mapping, tx: optax.GradientTransformation,
                       seed: int = 0) -> TrainState:
    """A fresh :class:`TrainState` at step 0 from ``{"params", "batch_stats"}``."""
    params = variables["params"]
    return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                      batch_stats=variables.get("batch_stats", {}), opt_state=tx.init(params),
                      skipped_steps=jnp.zeros((), jnp.int32),
                      rng=jax.random.key_data(jax.random.PRNGKey(seed)))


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


def _shape_spec(x) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(np.shape(x), jnp.result_type(x))


def _make_lazy_init(model: CTMVSNet):
    def init(key, images, proj, depth_values):
        return model.lazy_init(key, images, proj, depth_values)

    return jax.jit(init)


@functools.lru_cache(maxsize=8)
def _jitted_lazy_init(model: CTMVSNet, specs_key):
    del specs_key  # part of the cache key only
    return _make_lazy_init(model)


def init_variables(model: CTMVSNet, images, proj_matrices, depth_values, seed: int = 0,
                   keep_compiled: bool = True) -> dict:
    """Fresh variables of ``model`` from the model's own initialisers (no forward computation).

    Only shapes of the inputs are used (arrays or ``jax.ShapeDtypeStruct``; parameter shapes do
    not depend on batch, views or image size). The key is XLA's ``rbg`` generator: compiling
    threefry for the model's ~370 parameter initialisers takes minutes on CPU.
    ``keep_compiled``: cache the compiled initialiser for the next call (~12 s to compile on
    2 CPU cores; it keeps ~0.16 GB resident); training, which initialises once, passes False.
    """
    specs = jax.tree.map(_shape_spec, (images, proj_matrices, depth_values))
    key = (jax.tree.structure(specs),
           tuple((s.shape, str(s.dtype)) for s in jax.tree.leaves(specs)))
    init = _jitted_lazy_init(model, key) if keep_compiled else _make_lazy_init(model)
    variables = init(jax.random.key(seed, impl="rbg"), *specs)
    return {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}


def unused_parameters(model: CTMVSNet, variables: Mapping, images, proj_matrices,
                      depth_values) -> frozenset[tuple[str, ...]]:
    """Parameters that a training forward never touches (paths under ``params``).

    Found from the model's structure: the modules a train-mode ``apply`` calls are recorded with
    ``nn.intercept_methods`` (abstractly, under ``jax.eval_shape``: nothing is computed); a
    parameter whose module is never called gets no gradient. For CT-MVSNet these are the unused
    ``conv0_*`` input branch of each 3D U-Net (conv kernel and BN scale / bias).
    """
    called = set()

    def record(next_fun, args, kwargs, context):
        called.add(tuple(context.module.path))
        return next_fun(*args, **kwargs)

    def forward(variables, images, proj_matrices, depth_values):
        with nn.intercept_methods(record):
            return model.apply(variables, images, proj_matrices, depth_values, train=True,
                               mutable=["batch_stats"])

    specs = jax.tree.map(_shape_spec, (variables, images, proj_matrices, depth_values))
    jax.eval_shape(forward, *specs)
    return frozenset(p for p in flatten_dict(variables["params"]) if p[:-1] not in called)


# ----------------------------------------------------------------------------------------------
# Steps
# ----------------------------------------------------------------------------------------------

def model_inputs(batch: Mapping):
    """``(images [B, N, 3, H, W], proj_matrices {stage: [B, N, 2, 4, 4]}, depth_values [B, D])``."""
    return batch["images"], batch["proj_matrices"], batch["depth_values"]


def _teacher_hypotheses(batch: Mapping):
    """Optional ``batch["teacher_hypotheses"] = {stage name: [B, D, h, w]}`` -> model indices."""
    forced = batch.get("teacher_hypotheses")
    if not forced:
        return None
    return {STAGE_NAMES.index(name): value for name, value in forced.items()}


def compute_gradients(params, batch_stats, batch: Mapping, *, model: CTMVSNet,
                      weights: LossWeights):
    """Train-mode forward, :func:`~ctmvs_jax.losses.cascade_loss` and its gradient on one device.

    ``batch`` may carry ``teacher_hypotheses`` ``{stage: [B, D, h, w]}`` (fixed hypotheses) and
    ``teacher_target_index`` ``{stage: [B, h, w]}`` (fixed CE bins), e.g. for parity checks.
    The previous stage's depth enters the next stage's hypotheses without gradient (the model's
    ``stop_gradient``), as the official ``depth.detach()``.

    Returns:
      ``(terms, new_batch_stats, outputs, grads)``; ``terms["total"]`` is the loss.
    """
    images, proj, depth_values = model_inputs(batch)

    def loss_fn(params):
        outputs, updates = model.apply(
            {"params": params, "batch_stats": batch_stats}, images, proj, depth_values,
            train=True, mutable=["batch_stats"], stage_hypotheses=_teacher_hypotheses(batch))
        loss, terms = cascade_loss(outputs, batch, weights, batch.get("teacher_target_index"))
        return loss, (terms, updates["batch_stats"], outputs)

    (_, (terms, new_stats, outputs)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    return terms, new_stats, outputs, grads


def _stage_metrics(outputs: Mapping, batch: Mapping) -> dict:
    metrics = {}
    for stage in STAGE_NAMES:
        values = batch_depth_metrics(outputs[stage]["depth"], batch["depth"][stage],
                                     batch["mask"][stage])
        metrics.update({f"{stage}/{k}": v for k, v in values.items()})
    return metrics


def train_step(state: TrainState, batch: Mapping, *, model: CTMVSNet,
               tx: optax.GradientTransformation, weights: LossWeights,
               schedule: optax.Schedule, axis_name: str | None = AXIS):
    """One optimisation step (call under ``jax.pmap(axis_name=axis_name)``, or with
    ``axis_name=None`` on one device).

    Args:
      state: the (per-device) :class:`TrainState`.
      batch: per-device batch, leaves ``[B, ...]`` (see :mod:`ctmvs_jax.data.samples`).
    Returns:
      ``(new_state, metrics, preview)``: scalar metrics (``loss/*``, per-stage depth errors,
      ``grad_norm``, ``lr``, ``finite``), identical on every device; ``preview`` the final depth
      ``[B, H, W]`` for images.
    """
    terms, new_stats, outputs, grads = compute_gradients(state.params, state.batch_stats, batch,
                                                         model=model, weights=weights)
    metrics = {f"loss/{k}": v for k, v in terms.items()}
    metrics.update(_stage_metrics(outputs, batch))
    if axis_name is not None:
        grads = jax.lax.pmean(grads, axis_name)
        metrics = jax.lax.pmean(metrics, axis_name)
    grad_norm = optax.tree.norm(grads)
    finite = jnp.isfinite(metrics["loss/total"]) & jnp.isfinite(grad_norm)
    updated = state.apply_gradients(grads, tx, new_stats)
    new_state = jax.tree.map(lambda new, old: jnp.where(finite, new, old), updated, state)
    new_state = new_state.replace(skipped_steps=state.skipped_steps + (~finite).astype(jnp.int32))
    metrics.update(grad_norm=grad_norm, lr=schedule(state.step), finite=finite.astype(jnp.float32))
    return new_state, metrics, outputs["depth"]


def eval_step(state: TrainState, batch: Mapping, *, model: CTMVSNet, axis_name: str | None = AXIS):
    """Inference-mode forward (running BatchNorm statistics) and metric sums over the batch.

    Rows with ``batch["valid"] == False`` (padding of the last batch) count zero.

    Returns:
      ``(sums, depth)``: ``sums[f"{stage}/{metric}"]`` are sums over valid images of the
      per-image :func:`~ctmvs_jax.losses.depth_metrics` (summed over devices too), ``sums
      ["images"]`` the number of valid images; ``depth`` ``[B, H, W]`` the final depth.
    """
    images, proj, depth_values = model_inputs(batch)
    outputs = model.apply({"params": state.params, "batch_stats": state.batch_stats}, images,
                          proj, depth_values, train=False)
    weight = batch["valid"].astype(jnp.float32)
    sums = {"images": jnp.sum(weight)}
    for stage in STAGE_NAMES:
        per_image = depth_metrics(outputs[stage]["depth"], batch["depth"][stage],
                                  batch["mask"][stage])
        sums.update({f"{stage}/{k}": jnp.sum(v * weight) for k, v in per_image.items()})
    if axis_name is not None:
        sums = jax.lax.psum(sums, axis_name)
    return sums, outputs["depth"]


def summarize_eval_sums(sums: Mapping[str, float]) -> dict[str, float]:
    """Per-image means from :func:`eval_step` sums; ``{stage}/epe`` pools every valid pixel."""
    images = max(float(sums["images"]), 1.0)
    out = {}
    for stage in STAGE_NAMES:
        for key, value in sums.items():
            if not key.startswith(stage + "/"):
                continue
            name = key.split("/", 1)[1]
            if name in ("abs_error_sum", "valid_pixels"):
                continue
            out[key] = float(value) / images
        out[f"{stage}/epe"] = float(sums[f"{stage}/abs_error_sum"]) / max(
            float(sums[f"{stage}/valid_pixels"]), 1.0)
    return out


class StepFunctions(NamedTuple):
    """The compiled pieces of one training setup (cached: see :func:`build_step_functions`)."""

    tx: optax.GradientTransformation
    schedule: optax.Schedule
    train_step: Callable  # pmapped (state, batch) -> (state, metrics, preview)
    eval_step: Callable  # pmapped (state, batch) -> (sums, depth)


def _optimizer_key(config: TrainConfig) -> TrainConfig:
    """The TrainConfig fields that shape the optimiser and loss (others reset: cache key)."""
    defaults = TrainConfig()
    keep = {"lr", "lr_milestones", "lr_gamma", "warmup_iters", "warmup_factor", "weight_decay",
            "adam_b1", "adam_b2", "ce_weight", "fm_weight", "fm_clamp", "fm_eps", "stage_weights"}
    return dataclasses.replace(
        config, **{f.name: getattr(defaults, f.name) for f in dataclasses.fields(config)
                   if f.name not in keep})


def loss_weights(config: TrainConfig) -> LossWeights:
    """The :class:`~ctmvs_jax.losses.LossWeights` of a :class:`TrainConfig`."""
    return LossWeights(ce_weight=config.ce_weight, fm_weight=config.fm_weight,
                       stage_weights=tuple(config.stage_weights), fm_clamp=tuple(config.fm_clamp),
                       fm_eps=config.fm_eps)


@functools.lru_cache(maxsize=8)
def _cached_step_functions(model_config: CTMVSNetConfig, train_config: TrainConfig,
                           steps_per_epoch: int, frozen: frozenset) -> StepFunctions:
    model = CTMVSNet(model_config, axis_name=AXIS)
    tx = make_optimizer(train_config, steps_per_epoch, frozen)
    schedule = learning_rate_schedule(train_config, steps_per_epoch)
    p_train = jax.pmap(functools.partial(train_step, model=model, tx=tx,
                                         weights=loss_weights(train_config), schedule=schedule,
                                         axis_name=AXIS),
                       axis_name=AXIS, donate_argnums=(0,))
    p_eval = jax.pmap(functools.partial(eval_step, model=model, axis_name=AXIS), axis_name=AXIS)
    return StepFunctions(tx, schedule, p_train, p_eval)


def build_step_functions(model_config: CTMVSNetConfig, train_config: TrainConfig,
                         steps_per_epoch: int, frozen: Iterable[tuple[str, ...]]) -> StepFunctions:
    """Optimiser, schedule and the pmapped train / eval steps.

    Cached on the fields that define them, so repeated runs in one process (resume, tests) reuse
    the compiled steps.
    """
    return _cached_step_functions(model_config, _optimizer_key(train_config), int(steps_per_epoch),
                                  frozenset(frozen))


class BatchSizeError(ValueError):
    """A batch size that does not fit the devices."""


def per_device_batch_size(config: TrainConfig, device_count: int, local_device_count: int) -> int:
    """Samples per device: ``config.batch_size``, or ``global_batch_size / device_count``.

    Raises :class:`BatchSizeError` when ``global_batch_size`` does not divide over the devices.
    """
    if config.global_batch_size is None:
        if config.batch_size < 1:
            raise BatchSizeError(f"train.batch_size: expected >= 1 sample per device, got "
                                 f"{config.batch_size}")
        return config.batch_size
    if config.global_batch_size < 1 or config.global_batch_size % device_count:
        raise BatchSizeError(
            f"train.global_batch_size={config.global_batch_size} does not divide over the "
            f"{device_count} devices ({device_count // max(local_device_count, 1)} processes x "
            f"{local_device_count} local): use a multiple of {device_count}, or set "
            f"train.batch_size (per device)")
    return config.global_batch_size // device_count


# ----------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------

class CheckpointMismatchError(ValueError):
    """A checkpoint whose tree or shapes do not fit the model / optimiser of the config."""


def _describe_path(path: tuple) -> str:
    keys = tuple(str(getattr(k, "key", getattr(k, "name", k))) for k in path)
    text = "/".join(keys)
    if len(keys) > 2 and keys[0] in ("params", "batch_stats"):
        try:
            text += f" (official {flax_path_to_official(keys)})"
        except (KeyError, ValueError):
            pass
    return text


def _compare_to_template(saved, template) -> list[str]:
    """Differences in structure and shape between checkpoint metadata and a template state."""
    saved_flat = {p: v for p, v in jax.tree_util.tree_leaves_with_path(saved)}
    template_flat = {p: v for p, v in jax.tree_util.tree_leaves_with_path(template)}
    saved_keys = {_describe_path(p): v for p, v in saved_flat.items()}
    template_keys = {_describe_path(p): v for p, v in template_flat.items()}
    problems = []
    for key in sorted(set(template_keys) - set(saved_keys)):
        problems.append(f"missing in the checkpoint: {key}")
    for key in sorted(set(saved_keys) - set(template_keys)):
        problems.append(f"not in the model: {key}")
    for key in sorted(set(saved_keys) & set(template_keys)):
        saved_shape = tuple(getattr(saved_keys[key], "shape", ()))
        expected = tuple(np.shape(template_keys[key]))
        if saved_shape != expected:
            problems.append(f"{key}: checkpoint {saved_shape}, config expects {expected}")
    return problems


class Checkpoints:
    """Orbax checkpoints of a run: ``directory/<iteration>/{state, meta}``.

    Saves are atomic (orbax writes to a temporary folder and renames it when complete). The last
    ``keep`` checkpoints are kept, plus the one with the lowest ``best_metric`` among those saved
    with metrics (validation).

    Args:
      directory: the checkpoint folder (created).
      keep: how many of the latest checkpoints to keep.
      best_metric: metrics key whose minimum marks the best checkpoint.
    """

    def __init__(self, directory: str | os.PathLike, keep: int = 3, best_metric: str = BEST_METRIC):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.directory = Path(directory).absolute()
        self.best_metric = best_metric
        policies = ocp.checkpoint_managers
        preservation = policies.AnyPreservationPolicy([
            policies.LatestN(n=max(int(keep), 1)),
            policies.BestN(get_metric_fn=lambda metrics: metrics[best_metric], reverse=True, n=1,
                           keep_checkpoints_without_metrics=False),
        ])
        # best_fn / best_mode only make orbax write each step's metrics to disk (and read them
        # back when a resumed run re-opens the folder); the preservation policy decides.
        options = ocp.CheckpointManagerOptions(
            preservation_policy=preservation, create=True, cleanup_tmp_directories=True,
            best_fn=lambda metrics: metrics[best_metric], best_mode="min")
        # Registered handlers let a fresh manager read metadata of existing checkpoints.
        self.manager = ocp.CheckpointManager(
            self.directory, options=options,
            item_handlers={"state": ocp.StandardCheckpointHandler(),
                           "meta": ocp.JsonCheckpointHandler()})

    def steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def save(self, iteration: int, state: TrainState, meta: Mapping,
             metrics: Mapping[str, float] | None = None) -> bool:
        """Save an unreplicated ``state`` and JSON ``meta`` under ``iteration`` (once per step)."""
        if iteration in self.manager.all_steps():
            return False
        ocp = self._ocp
        self.manager.save(int(iteration), args=ocp.args.Composite(
            state=ocp.args.StandardSave(jax.device_get(state)), meta=ocp.args.JsonSave(dict(meta))),
            metrics=None if metrics is None else {k: float(v) for k, v in metrics.items()})
        return True

    def restore(self, template: TrainState, step: int | None = None):
        """The latest readable checkpoint (or ``step``) as ``(state, meta, step)``; None if none.

        A checkpoint that cannot be read is reported (``logging.warning``) and the previous one
        tried. Raises :class:`CheckpointMismatchError` when a readable checkpoint's tree or shapes
        do not fit ``template`` (a checkpoint of another model configuration).
        """
        ocp = self._ocp
        candidates = [step] if step is not None else sorted(self.manager.all_steps(), reverse=True)
        abstract = jax.tree.map(_shape_spec, template)
        for candidate in candidates:
            try:
                saved = self.manager.item_metadata(candidate)["state"]
            except Exception as err:  # noqa: BLE001 - any unreadable checkpoint falls back
                self._report_unreadable(candidate, err, candidates)
                continue
            if saved is None:
                self._report_unreadable(candidate, ValueError("no metadata"), candidates)
                continue
            problems = _compare_to_template(saved, template)
            if problems:
                raise CheckpointMismatchError(
                    f"checkpoint {self.directory / str(candidate)} does not fit the model and "
                    f"optimiser of this config ({len(problems)} differences):\n  "
                    + "\n  ".join(problems[:20]))
            try:
                restored = self.manager.restore(candidate, args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()))
            except Exception as err:  # noqa: BLE001
                self._report_unreadable(candidate, err, candidates)
                continue
            return restored["state"], dict(restored["meta"]), candidate
        return None

    def _report_unreadable(self, step, err, candidates):
        older = [c for c in candidates if c < step]
        logger.warning("checkpoint %s is unreadable (%s: %s); %s", self.directory / str(step),
                       type(err).__name__, str(err).splitlines()[0] if str(err) else "",
                       f"falling back to step {older[0]}" if older else "no older checkpoint left")

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def restore_variables(path: str | os.PathLike, template: Mapping) -> dict:
    """``{"params", "batch_stats"}`` from a checkpoint to start another run from (fine-tuning).

    ``path``: one of our checkpoint folders (``.../checkpoints`` = its latest step, or
    ``.../checkpoints/<step>``), an official PyTorch ``.ckpt`` (needs torch) or a state_dict
    ``.npz``. ``template``: variables of the model to fill (shapes are checked).
    """
    from ctmvs_jax import convert

    path = Path(path).absolute()  # orbax wants absolute paths
    if not path.exists():
        raise FileNotFoundError(f"init checkpoint not found: {path.resolve()}")
    if path.is_file():
        state_dict = (convert.load_state_dict_npz(path) if path.suffix == ".npz"
                      else convert.load_torch_checkpoint(path))
        return convert.torch_to_flax(state_dict, template)
    import orbax.checkpoint as ocp

    step_dir = path
    if not (path / "state").is_dir():
        steps = sorted(int(p.name) for p in path.iterdir() if p.name.isdigit())
        if not steps:
            raise FileNotFoundError(f"{path.resolve()}: no checkpoint steps (expected "
                                    f"<step>/state)")
        step_dir = path / str(steps[-1])
    restored = ocp.StandardCheckpointer().restore(step_dir / "state")
    variables = {"params": restored["params"], "batch_stats": restored["batch_stats"]}
    problems = _compare_to_template(variables, dict(template))
    if problems:
        raise CheckpointMismatchError(f"{step_dir}: does not fit the model ({len(problems)} "
                                      f"differences):\n  " + "\n  ".join(problems[:20]))
    return variables


# ----------------------------------------------------------------------------------------------
# Logging
# ----------------------------------------------------------------------------------------------

class SummaryWriter:
    """TensorBoard scalars and images through ``tensorboardX`` (no TensorFlow); a no-op on
    processes other than 0."""

    def __init__(self, logdir: str | os.PathLike, enabled: bool = True):
        self._writer = None
        if enabled:
            from tensorboardX import SummaryWriter as TBWriter

            self._writer = TBWriter(str(logdir))

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        if self._writer is not None:
            for key, value in values.items():
                self._writer.add_scalar(key, float(value), int(step))

    def images(self, step: int, images: Mapping[str, np.ndarray]) -> None:
        """``images``: name -> ``[H, W, 3]`` uint8."""
        if self._writer is not None:
            for key, image in images.items():
                self._writer.add_image(key, image, int(step), dataformats="HWC")

    def flush(self) -> None:
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()


def depth_images(image: np.ndarray, depth: np.ndarray, depth_gt: np.ndarray, mask: np.ndarray,
                 depth_range: tuple[float, float], interval: float) -> dict[str, np.ndarray]:
    """TensorBoard images of one sample: reference image ``[3, H, W]`` in [0, 1], predicted /
    GT depth ``[H, W]`` coloured over ``depth_range``, and the error (0 to
    ``ERROR_IMAGE_INTERVALS`` intervals) on valid pixels (others in the previews' invalid
    colour, :func:`ctmvs_jax.visualize.colorize`)."""
    from ctmvs_jax.visualize import colorize

    valid = mask > 0.5
    lo, hi = depth_range
    return {
        "ref_image": (np.clip(np.moveaxis(image, 0, -1), 0, 1) * 255).astype(np.uint8),
        "depth_pred": colorize(depth, lo, hi, "viridis"),
        "depth_gt": colorize(depth_gt, lo, hi, "viridis", mask=valid),
        "depth_error": colorize(np.abs(depth - depth_gt), 0.0, ERROR_IMAGE_INTERVALS * interval,
                                "magma", mask=valid),
    }


def _sample_images(batch: Mapping, depth: np.ndarray) -> dict[str, np.ndarray]:
    """Images of the first sample of a pmapped batch (leaves ``[devices, B, ...]``)."""
    dv = np.asarray(batch["depth_values"][0, 0])
    interval = float(dv[1] - dv[0]) if len(dv) > 1 else 1.0
    return depth_images(np.asarray(batch["images"][0, 0, 0]), np.asarray(depth[0, 0]),
                        np.asarray(batch["depth"]["stage3"][0, 0]),
                        np.asarray(batch["mask"]["stage3"][0, 0]), (float(dv[0]), float(dv[-1])),
                        interval)


# ----------------------------------------------------------------------------------------------
# The loop
# ----------------------------------------------------------------------------------------------

def maybe_initialize_distributed() -> bool:
    """``jax.distributed.initialize()`` when a multi-process environment is present
    (``JAX_COORDINATOR_ADDRESS``, a SLURM job of several tasks or an Open MPI world > 1)."""
    env = os.environ
    multi = ("JAX_COORDINATOR_ADDRESS" in env
             or int(env.get("SLURM_NTASKS", "1")) > 1
             or int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1)
    if multi:
        jax.distributed.initialize()
    return multi


def _device_batch(batch: Mapping) -> dict:
    """Drop string leaves (scan names) that cannot go to the device."""
    out = {}
    for key, value in batch.items():
        if isinstance(value, Mapping):
            out[key] = _device_batch(value)
        elif not (isinstance(value, np.ndarray) and value.dtype.kind in "USO"):
            out[key] = value
    return out


def _example_inputs(sample: Mapping):
    """Batch-1 model inputs from one dataset sample (for init and structure analysis)."""
    images = np.asarray(sample["images"])[None]
    proj = {k: np.asarray(v)[None] for k, v in sample["proj_matrices"].items()}
    return images, proj, np.asarray(sample["depth_values"])[None]


class TrainingSetup(NamedTuple):
    """What a run needs before its first step (see :func:`setup_training`)."""

    train_pipe: Any  # ctmvs_jax.data.Pipeline
    val_pipe: Any
    steps: StepFunctions
    state: TrainState  # unreplicated, at step 0
    frozen: frozenset
    total_iterations: int


def setup_training(config: Config) -> TrainingSetup:
    """Data pipelines, fresh variables (or ``train.init_from``), frozen parameters, the compiled
    steps and the initial state of ``config``.

    Raises ``FileNotFoundError`` when ``config.data.root`` does not exist and ``ValueError`` when
    the batch size does not divide over the devices.
    """
    from ctmvs_jax.data import Pipeline, build_dataset

    tcfg = config.train
    root = Path(config.data.root)
    if not root.is_dir():
        raise FileNotFoundError(f"data.root={str(root)!r}: folder {root.resolve()} does not exist")
    local_devices = jax.local_device_count()
    per_device = per_device_batch_size(tcfg, jax.device_count(), local_devices)
    pipe_kw = dict(batch_size_per_device=per_device, num_devices=local_devices,
                   num_workers=config.data.num_workers, prefetch=config.data.prefetch,
                   process_index=jax.process_index(), process_count=jax.process_count())
    train_set = build_dataset(config.data, "train")
    train_pipe = Pipeline(train_set, shuffle=True, seed=tcfg.seed, drop_last=True, **pipe_kw)
    val_pipe = Pipeline(build_dataset(config.data, "val"), shuffle=False, drop_last=False,
                        **pipe_kw)
    total_iterations = tcfg.epochs * train_pipe.steps_per_epoch
    if tcfg.max_steps is not None:
        total_iterations = min(total_iterations, tcfg.max_steps)

    inputs = _example_inputs(train_set[0])
    init_model = CTMVSNet(config.model)
    variables = init_variables(init_model, *inputs, seed=tcfg.seed, keep_compiled=False)
    if tcfg.init_from:
        variables = restore_variables(tcfg.init_from, variables)
        logger.info("initialised the weights from %s", tcfg.init_from)
    frozen = unused_parameters(init_model, variables, *inputs)
    steps = build_step_functions(config.model, tcfg, train_pipe.steps_per_epoch, frozen)
    state = create_train_state(variables, steps.tx, tcfg.seed)
    return TrainingSetup(train_pipe, val_pipe, steps, state, frozen, total_iterations)


def evaluate(steps: StepFunctions, state: TrainState, pipeline, max_batches: int | None = None):
    """Validation over one pass of ``pipeline`` (from its start) with a replicated ``state``.

    Returns:
      ``(metrics, (first batch, its depth))`` with ``metrics`` keys ``val/{stage}/{metric}``.
    """
    pipeline.restore({"epoch": 0, "step": 0})
    totals, first = None, None
    for index, batch in enumerate(pipeline):
        if max_batches is not None and index >= max_batches:
            break
        sums, depth = steps.eval_step(state, _device_batch(batch))
        sums = jax.device_get(jax.tree.map(lambda x: x[0], sums))
        totals = sums if totals is None else jax.tree.map(np.add, totals, sums)
        if first is None:
            first = (batch, np.asarray(depth))
    if totals is None:
        raise ValueError("evaluate: the validation pipeline yielded no batch")
    return {f"val/{k}": v for k, v in summarize_eval_sums(totals).items()}, first


def _mean_metrics(history: list) -> dict[str, float]:
    fetched = jax.device_get(history)
    return {k: float(np.mean([m[k][0] for m in fetched])) for k in fetched[0]}


class _RunLog:
    """Scalars every ``log_every`` iterations (means over the window), images, skip warnings."""

    def __init__(self, writer: SummaryWriter, bar, log_every: int, global_batch: int,
                 skipped: int):
        self.writer, self.bar = writer, bar
        self.log_every, self.global_batch = log_every, global_batch
        self.window, self.start, self.skipped = [], time.perf_counter(), skipped
        self.history = []

    def step(self, iteration: int, metrics, state, last: bool) -> None:
        self.window.append(metrics)
        self.bar.update(1)
        due = last or (self.log_every > 0 and iteration % self.log_every == 0)
        if not due:
            return
        means = _mean_metrics(self.window)
        skipped = int(unreplicate(state.skipped_steps))
        means["skipped_steps"] = skipped
        means["throughput/samples_per_s"] = (len(self.window) * self.global_batch
                                             / max(time.perf_counter() - self.start, 1e-9))
        if skipped > self.skipped:
            logger.warning("iteration %d: %d step(s) with a non-finite loss or gradient skipped "
                           "(state left untouched; %d in total)", iteration,
                           skipped - self.skipped, skipped)
        self.writer.scalars(iteration, {f"train/{k}": v for k, v in means.items()})
        self.history.append((iteration, means))
        self.bar.set_postfix(loss=f"{means['loss/total']:.3f}",
                             samples_s=f"{means['throughput/samples_per_s']:.2f}")
        if self.bar.disable:  # no bar: the same line in the log
            logger.info("iteration %d: loss %.4f, stage3 abs error %.4g, %.3f samples/s",
                        iteration, means["loss/total"], means["stage3/abs_depth_error"],
                        means["throughput/samples_per_s"])
        self.window, self.start, self.skipped = [], time.perf_counter(), skipped


def train_and_evaluate(config: Config, workdir: str | os.PathLike, *, resume: bool = False,
                       progress: bool = True) -> dict:
    """Train ``config`` and write checkpoints / TensorBoard logs under ``workdir``.

    Validates after every ``validate_every`` epochs (and the last) and checkpoints there (with
    the validation metrics), every ``checkpoint_every`` iterations, and at the end.

    Args:
      config: model, data and training settings (``config.data.root`` must exist).
      workdir: run folder (``checkpoints/``, TensorBoard event files).
      resume: continue from the latest readable checkpoint in ``workdir/checkpoints``: step,
        optimiser state (and with it the schedule), RNG and data position.
      progress: show a tqdm bar.
    Returns:
      ``{"state": final unreplicated TrainState (host), "iteration", "skipped_steps", "val": last
      validation metrics, "val_history": [(iteration, metrics)], "train_history":
      [(iteration, metrics)]}``.
    """
    from tqdm.auto import tqdm

    tcfg = config.train
    workdir = Path(workdir)
    setup = setup_training(config)
    train_pipe, steps, state = setup.train_pipe, setup.steps, setup.state
    checkpoints = Checkpoints(workdir / "checkpoints", tcfg.keep_checkpoints)
    if resume:
        restored = checkpoints.restore(state)
        if restored is None:
            logger.warning("resume: no checkpoint under %s; starting from scratch",
                           checkpoints.directory)
        else:
            state, meta, saved = restored
            train_pipe.restore(meta["data"])
            logger.info("resumed from %s (data position %s)", checkpoints.directory / str(saved),
                        meta["data"])
    state = replicate(state)
    is_main = jax.process_index() == 0
    writer = SummaryWriter(workdir, enabled=is_main)
    result = {"val_history": [], "val": None}

    def validate(state, iteration):
        metrics, (batch, depth) = evaluate(steps, state, setup.val_pipe, tcfg.max_val_batches)
        writer.scalars(iteration, metrics)
        writer.images(iteration, {f"val/{k}": v for k, v in _sample_images(batch, depth).items()})
        result["val_history"].append((iteration, metrics))
        result["val"] = metrics
        logger.info("iteration %d: %s", iteration, ", ".join(
            f"{k}={v:.4g}" for k, v in metrics.items() if k.startswith("val/stage3/")))
        return metrics

    def save(state, iteration, metrics=None):
        meta = {"data": train_pipe.state(), "iteration": iteration,
                "config": dataclasses.asdict(config)}
        checkpoints.save(iteration, unreplicate(state), meta, metrics)

    iteration = int(unreplicate(state.iteration))
    total = setup.total_iterations
    if tcfg.validate_at_start and iteration == 0:
        validate(state, 0)
    bar = tqdm(total=total, initial=iteration, disable=not (progress and is_main), desc="train",
               unit="it", dynamic_ncols=True)
    log = _RunLog(writer, bar, tcfg.log_every, train_pipe.global_batch_size,
                  int(unreplicate(state.skipped_steps)))
    try:
        while iteration < total:
            for batch in train_pipe:
                state, metrics, preview = steps.train_step(state, _device_batch(batch))
                iteration += 1
                log.step(iteration, metrics, state, last=iteration == total)
                if tcfg.image_every and iteration % tcfg.image_every == 0:
                    writer.images(iteration, {f"train/{k}": v for k, v in
                                              _sample_images(batch, np.asarray(preview)).items()})
                if tcfg.checkpoint_every and iteration % tcfg.checkpoint_every == 0:
                    save(state, iteration)
                if iteration >= total:
                    break
            position = train_pipe.state()
            if position["step"] == 0:  # an epoch ended
                epoch = position["epoch"]
                due = tcfg.validate_every and epoch % tcfg.validate_every == 0
                metrics = validate(state, iteration) if due or epoch == tcfg.epochs else None
                save(state, iteration, metrics)
            writer.flush()
        validated = result["val_history"] and result["val_history"][-1][0] == iteration
        save(state, iteration, None if validated else validate(state, iteration))
    finally:
        bar.close()
        checkpoints.close()
        writer.close()
    final = jax.device_get(unreplicate(state))
    result.update(state=final, iteration=iteration, skipped_steps=int(final.skipped_steps),
                  train_history=log.history)
    return result
