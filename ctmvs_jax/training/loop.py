"""The training loop: set-up (data, weights, frozen parameters, compiled steps), validation, and
:func:`train_and_evaluate` (tqdm, TensorBoard, checkpoints, resume of step, optimiser, schedule
and data position, clean stops on SIGTERM / Ctrl-C).

JAX dispatches steps asynchronously; :class:`StepsInFlight` keeps the loop at most
:data:`STEPS_IN_FLIGHT` steps ahead of the device, so that a stop signal is acted on within
that many steps (not a whole logging window of queued steps: on 2 CPU cores, 25 steps of
~7 s, about 3.5 minutes, measured 2026-12-21) and the progress bar counts finished steps.
"""

from __future__ import annotations

import collections
import logging
import os
import time
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple

import dataclasses
import jax
import numpy as np

from ctmvs_jax.config import Config, TrainConfig
from ctmvs_jax.model import CTMVSNet
from ctmvs_jax.training.checkpoints import (Checkpoints, ConfigChangedError, check_workdir,
                                            config_differences)
from ctmvs_jax.training.optim import unused_parameters
from ctmvs_jax.training.preemption import StopRequest
from ctmvs_jax.training.state import TrainState, create_train_state, replicate, unreplicate
from ctmvs_jax.training.steps import StepFunctions, build_step_functions, summarize_eval_sums
from ctmvs_jax.training.summaries import SummaryWriter, TrainingLog, sample_images
from ctmvs_jax.weights import init_variables, load_variables

logger = logging.getLogger(__name__)

__all__ = ["STEPS_IN_FLIGHT", "StepsInFlight", "maybe_initialize_distributed", "device_arrays",
           "example_inputs", "check_inputs", "BatchSizeError", "per_device_batch_size",
           "TrainingSetup", "setup_training", "evaluate", "train_and_evaluate"]


STEPS_IN_FLIGHT = 2
"""Train steps dispatched but not finished, at most: after dispatching step ``i + 1`` the loop
waits for step ``i - 1``, so step ``i`` runs while ``i + 1`` is queued and the host prepares
``i + 2``."""


class StepsInFlight:
    """A bound on asynchronously dispatched work: :meth:`add` records one step's outputs and,
    past ``limit`` outstanding steps, waits for the oldest to finish."""

    def __init__(self, limit: int = STEPS_IN_FLIGHT):
        if limit < 1:
            raise ValueError(f"StepsInFlight: limit must be >= 1, got {limit}")
        self.limit = limit
        self._pending = collections.deque()

    def add(self, outputs) -> None:
        self._pending.append(outputs)
        while len(self._pending) > self.limit:
            jax.block_until_ready(self._pending.popleft())

    def __len__(self) -> int:
        return len(self._pending)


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


def device_arrays(batch: Mapping) -> dict:
    """``batch`` (nested mappings of arrays) without its string leaves (scan names), which
    cannot go to the device; the arrays themselves are not copied."""
    out = {}
    for key, value in batch.items():
        if isinstance(value, Mapping):
            out[key] = device_arrays(value)
        elif not (isinstance(value, np.ndarray) and value.dtype.kind in "USO"):
            out[key] = value
    return out


def example_inputs(sample: Mapping):
    """Batch-1 model inputs ``(images [1, N, 3, H, W], proj {stage: [1, N, 2, 4, 4]},
    depth_values [1, D])`` from one dataset sample (for init and structure analysis)."""
    images = np.asarray(sample["images"])[None]
    proj = {k: np.asarray(v)[None] for k, v in sample["proj_matrices"].items()}
    return images, proj, np.asarray(sample["depth_values"])[None]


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


class TrainingSetup(NamedTuple):
    """What a run needs before its first step (see :func:`setup_training`)."""

    train_pipe: Any  # ctmvs_jax.data.Pipeline
    val_pipe: Any
    steps: StepFunctions
    state: TrainState  # unreplicated, at step 0
    frozen: frozenset
    total_iterations: int


def check_inputs(datasets: Mapping[str, Any]) -> None:
    """Check that every view of every split's samples exists and fits the settings (images by
    their headers, cams, GT headers: :meth:`~ctmvs_jax.data.loader_base.MVSDataset.validate`
    with ``decode=False``), so that a missing lighting condition or view, or a scene of another
    image size, is one error naming the file before anything compiles, not a crash hours into
    the run. Loaders without files (the synthetic stream) are skipped."""
    for split, dataset in datasets.items():
        validate = getattr(dataset, "validate", None)
        if validate is None:
            continue
        started = time.perf_counter()
        views = validate(decode=False)
        logger.info("%s: checked the inputs of %d views (%d samples) in %.1f s", split, views,
                    len(dataset), time.perf_counter() - started)


def setup_training(config: Config) -> TrainingSetup:
    """Data pipelines, fresh variables (or ``train.init_from``), frozen parameters, the compiled
    steps and the initial state of ``config``.

    Raises ``FileNotFoundError`` when ``config.data.root`` or an input of a sample does not exist,
    ``MVSFormatError`` for an input that does not fit (:func:`check_inputs`), and ``ValueError``
    when the data does not fit the settings (e.g. fewer views than ``data.num_views``, a batch size
    that does not divide over the devices).
    """
    from ctmvs_jax.data import Pipeline, build_dataset

    tcfg = config.train
    root = Path(config.data.root)
    if config.data.dataset != "synthetic" and not root.is_dir():
        raise FileNotFoundError(f"data.root={str(root)!r}: folder {root.resolve()} does not exist")
    local_devices = jax.local_device_count()
    per_device = per_device_batch_size(tcfg, jax.device_count(), local_devices)
    pipe_kw = dict(batch_size_per_device=per_device, num_devices=local_devices,
                   num_workers=config.data.num_workers, prefetch=config.data.prefetch,
                   process_index=jax.process_index(), process_count=jax.process_count())
    train_set = build_dataset(config.data, "train")
    val_set = build_dataset(config.data, "val")
    check_inputs({"train": train_set, "val": val_set})
    train_pipe = Pipeline(train_set, shuffle=True, seed=tcfg.seed, drop_last=True, **pipe_kw)
    val_pipe = Pipeline(val_set, shuffle=False, drop_last=False, **pipe_kw)
    total_iterations = tcfg.epochs * train_pipe.steps_per_epoch
    if tcfg.max_steps is not None:
        total_iterations = min(total_iterations, tcfg.max_steps)

    inputs = example_inputs(train_set[0])
    init_model = CTMVSNet(config.model)
    if tcfg.init_from:  # any weights format (ctmvs_jax.weights); no random init to discard
        variables = load_variables(tcfg.init_from, config.model)
        logger.info("initialised the weights from %s", tcfg.init_from)
    else:
        variables = init_variables(init_model, *inputs, seed=tcfg.seed, keep_compiled=False)
    frozen = unused_parameters(init_model, variables, *inputs)
    steps = build_step_functions(config.model, config.optim, config.loss,
                                 train_pipe.steps_per_epoch, frozen)
    state = create_train_state(variables, steps.tx)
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
        sums, depth = steps.eval_step(state, device_arrays(batch))
        sums = jax.device_get(unreplicate(sums))
        totals = sums if totals is None else jax.tree.map(np.add, totals, sums)
        if first is None:
            first = (batch, np.asarray(depth))
    if totals is None:
        raise ValueError("evaluate: the validation pipeline yielded no batch")
    return {f"val/{k}": v for k, v in summarize_eval_sums(totals).items()}, first


def _resume_check(config: Config, directory: Path, allow_change: bool) -> Callable:
    def check(meta: dict, step: int) -> None:
        differences = config_differences(meta.get("config", {}), config)
        if not differences:
            return
        listed = "; ".join(differences)
        if not allow_change:
            raise ConfigChangedError(
                f"--resume: the settings differ from the run stored in {directory / str(step)}: "
                f"{listed}. Resume with the stored settings, or pass --allow-config-change "
                f"(allow_config_change=True) if the change is intended")
        logger.warning("resuming with changed settings (allowed): %s", listed)
    return check


def train_and_evaluate(config: Config, workdir: str | os.PathLike, *, resume: bool = False,
                       progress: bool = True, allow_config_change: bool = False,
                       setup: TrainingSetup | None = None,
                       on_step: Callable[[int], None] | None = None) -> dict:
    """Train ``config`` and write checkpoints / TensorBoard logs under ``workdir``.

    Validates after every ``validate_every`` epochs (and the last) and checkpoints there (with
    the validation metrics), every ``checkpoint_every`` iterations, and at the end. The run folder
    is checked writable before anything compiles; a failed asynchronous save stops the run at the
    next step (:class:`~ctmvs_jax.training.checkpoints.RunError`). SIGTERM / SIGINT save a
    checkpoint at the current step and return early (``result["interrupted"]``).

    Args:
      config: model, data and training settings (``config.data.root`` must exist).
      workdir: run folder (``checkpoints/``, TensorBoard event files).
      resume: continue from the latest readable checkpoint in ``workdir/checkpoints``: step,
        optimiser state (and with it the schedule) and data position. Unreadable newer steps
        are moved aside; settings that differ from the stored run's raise
        :class:`~ctmvs_jax.training.checkpoints.ConfigChangedError` unless
        ``allow_config_change``.
      progress: show a tqdm bar.
      setup: a ready :func:`setup_training` of ``config`` (else made here).
      on_step: called with the iteration after every step (e.g. progress hooks, tests).
    Returns:
      ``{"state": final unreplicated TrainState (host), "iteration", "skipped_steps", "val": last
      validation metrics, "val_history": [(iteration, metrics)], "train_history":
      [(iteration, metrics)], "interrupted": the stopping signal or None}``.
    """
    from tqdm.auto import tqdm

    tcfg = config.train
    workdir = Path(workdir)
    check_workdir(workdir)
    setup = setup or setup_training(config)
    train_pipe, steps, state = setup.train_pipe, setup.steps, setup.state
    checkpoints = Checkpoints(workdir / "checkpoints", tcfg.keep_checkpoints)
    try:
        if resume:
            restored = checkpoints.restore(
                state, quarantine=True,
                check_meta=_resume_check(config, checkpoints.directory, allow_config_change))
            if restored is None:
                logger.warning("resume: no checkpoint under %s; starting from scratch",
                               checkpoints.directory)
            else:
                state, meta, saved = restored
                train_pipe.restore(meta["data"])
                logger.info("resumed from %s (data position %s)",
                            checkpoints.directory / str(saved), meta["data"])
    except BaseException:
        checkpoints.manager.close()
        raise
    state = replicate(state)
    is_main = jax.process_index() == 0
    writer = SummaryWriter(workdir, enabled=is_main)
    result = {"val_history": [], "val": None, "interrupted": None}

    def validate(state, iteration):
        metrics, (batch, depth) = evaluate(steps, state, setup.val_pipe, tcfg.max_val_batches)
        writer.scalars(iteration, metrics)
        writer.images(iteration, {f"val/{k}": v for k, v in sample_images(batch, depth).items()})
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
    bar = tqdm(total=total, initial=iteration, disable=not (progress and is_main), desc="train",
               unit="it", dynamic_ncols=True)
    log = TrainingLog(writer, bar, tcfg.log_every, train_pipe.global_batch_size,
                      int(unreplicate(state.skipped_steps)))
    failed = True
    try:
        in_flight = StepsInFlight()
        first_step = True
        with StopRequest() as stop:
            if tcfg.validate_at_start and iteration == 0:
                validate(state, 0)
            while iteration < total and result["interrupted"] is None:
                for batch in train_pipe:
                    if first_step:  # jit compiles inside the call; execution is asynchronous
                        logger.info("compiling the train step (or loading it from the "
                                    "compilation cache): 1-2 minutes cold on 2 CPU cores")
                        started = time.perf_counter()
                    state, metrics, preview = steps.train_step(state, device_arrays(batch))
                    if first_step:
                        logger.info("train step ready after %.1f s", time.perf_counter() - started)
                        first_step = False
                    in_flight.add(metrics)
                    iteration += 1
                    checkpoints.check_errors()  # a failed background save stops the run here
                    log.step(iteration, metrics, state.skipped_steps, last=iteration == total)
                    if tcfg.image_every and iteration % tcfg.image_every == 0:
                        writer.images(iteration, {f"train/{k}": v for k, v in sample_images(
                            batch, np.asarray(preview)).items()})
                    # An epoch's end is saved below, with its validation metrics (a save
                    # without them here first would hide the step from the best-of retention).
                    if (tcfg.checkpoint_every and iteration % tcfg.checkpoint_every == 0
                            and train_pipe.state()["step"] != 0):
                        save(state, iteration)
                    if on_step is not None:
                        on_step(iteration)
                    if stop.should_stop(iteration, checkpoints.manager):
                        result["interrupted"] = stop.received
                        break
                    if iteration >= total:
                        break
                if result["interrupted"] is not None:
                    save(state, iteration)
                    break
                position = train_pipe.state()
                if position["step"] == 0:  # an epoch ended
                    epoch = position["epoch"]
                    due = tcfg.validate_every and epoch % tcfg.validate_every == 0
                    metrics = validate(state, iteration) if due or epoch == tcfg.epochs else None
                    save(state, iteration, metrics)
                writer.flush()
            if result["interrupted"] is None:
                validated = result["val_history"] and result["val_history"][-1][0] == iteration
                save(state, iteration, None if validated else validate(state, iteration))
            checkpoints.wait()
        failed = False
    finally:
        bar.close()
        writer.close()
        if failed:  # do not mask the error that is on its way out
            checkpoints.manager.close()
        else:
            checkpoints.close()
    if result["interrupted"] is not None:
        logger.warning("stopped by %s at iteration %d; checkpoint saved under %s",
                       result["interrupted"].name, iteration, checkpoints.directory)
    final = jax.device_get(unreplicate(state))
    result.update(state=final, iteration=iteration, skipped_steps=int(final.skipped_steps),
                  train_history=log.history)
    return result
