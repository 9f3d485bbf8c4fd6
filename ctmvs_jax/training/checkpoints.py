"""A run's checkpoints: orbax saves that resume exactly, keep the last ``k`` plus the best by
validation, recover from a corrupt step, surface failed saves, and refuse a resume whose settings
differ from the stored run's.

- :func:`check_workdir`: the run folder is writable (checked before anything compiles).
- :class:`Checkpoints`: ``directory/<iteration>/{state, meta}``. Saves are atomic (orbax writes a
  temporary folder and renames it when complete) and asynchronous; a failed save is raised as a
  :class:`RunError` at the next :meth:`Checkpoints.check_errors` (the loop calls it every step).
  :meth:`Checkpoints.restore` falls back from an unreadable step to the previous one, and with
  ``quarantine=True`` (resume) moves the unreadable step aside to ``directory/corrupt-<step>``
  (orbax ignores it), so the retrained step is saved again and retention only ever counts
  readable steps.
- :func:`config_differences`: the settings of a stored run that a resume may not change; a
  :class:`ConfigChangedError` names them.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from pathlib import Path
from typing import Any, Callable, Mapping

import jax

from ctmvs_jax.config import Config, upgrade_config_dict
from ctmvs_jax.training.optim import shape_spec
from ctmvs_jax.training.state import TrainState
from ctmvs_jax.weights import check_fit

logger = logging.getLogger(__name__)

BEST_METRIC = "val/stage3/abs_depth_error"
#: Fields a resumed run may change: the loop's length and cadence, logging, where the data is and
#: how it is loaded, memory-only model options, and the evaluation-only sections.
RESUMABLE_FIELDS = frozenset({
    "name", "train.epochs", "train.max_steps", "train.log_every", "train.image_every",
    "train.checkpoint_every", "train.keep_checkpoints", "train.validate_every",
    "train.validate_at_start", "train.max_val_batches", "train.init_from", "train.output_dir",
    "data.root", "data.num_workers", "data.prefetch", "data.max_h", "data.max_w",
    "data.light_idx", "data.test_list", "data.tnt_split", "data.tnt_cams",
    "model.remat_cost_regularizer", "model.remat_feature_heads", "model.remat_view_costs",
    "model.ops",
})
RESUMABLE_SECTIONS = frozenset({"fusion", "eval"})
#: The folder name an unreadable step is moved to (not a step name: orbax ignores it).
CORRUPT_PREFIX = "corrupt-"

__all__ = ["BEST_METRIC", "RESUMABLE_FIELDS", "RunError", "ConfigChangedError", "check_workdir",
           "config_differences", "Checkpoints"]


class RunError(RuntimeError):
    """A run that cannot go on for a reason the user can fix (one line: what, where, why)."""


class ConfigChangedError(RunError):
    """``--resume`` with settings that differ from the stored run's."""


def check_workdir(workdir: str | os.PathLike) -> Path:
    """Create ``workdir/checkpoints`` and prove it writable (a probe file written and removed);
    :class:`RunError` naming the folder otherwise. Returns the checkpoint folder."""
    folder = Path(workdir) / "checkpoints"
    probe = folder / f".write-probe-{os.getpid()}"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise RunError(f"run folder {Path(workdir).resolve()} is not writable "
                       f"({type(err).__name__}: {err.strerror or err}): choose another --workdir"
                       ) from None
    return folder


def _plain(value: Any) -> Any:
    return json.loads(json.dumps(value))


def config_differences(stored: Mapping[str, Any], config: Config) -> list[str]:
    """``["section.field: stored -> now", ...]`` for the fields a resume may not change
    (everything but :data:`RESUMABLE_FIELDS` and the fusion / eval sections). ``stored`` is a
    checkpoint's ``meta["config"]`` (older layouts upgraded); fields only one side knows (added
    or removed since) are not compared."""
    before = upgrade_config_dict(stored)
    now = _plain(dataclasses.asdict(config))
    differences = []
    for section, values in now.items():
        old = before.get(section)
        if section in RESUMABLE_SECTIONS or not isinstance(values, dict) or not isinstance(old, Mapping):
            continue
        for name, value in values.items():
            key = f"{section}.{name}"
            if key not in RESUMABLE_FIELDS and name in old and _plain(old[name]) != value:
                differences.append(f"{key}: {old[name]!r} -> {value!r}")
    return differences


def _tree(metadata):
    return getattr(metadata, "tree", metadata)


class Checkpoints:
    """Orbax checkpoints of a run: ``directory/<iteration>/{state, meta}``.

    The last ``keep`` checkpoints are kept, plus the one with the lowest ``best_metric`` among
    those saved with metrics (validation).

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

    def _save_failed(self, err: BaseException) -> RunError:
        first = str(err).splitlines()[0] if str(err) else ""
        return RunError(f"saving a checkpoint under {self.directory} failed "
                        f"({type(err).__name__}: {first})")

    def check_errors(self) -> None:
        """Raise a finished asynchronous save's error as a :class:`RunError`."""
        try:
            self.manager.check_for_errors()
        except Exception as err:  # noqa: BLE001 - orbax re-raises whatever the save thread hit
            raise self._save_failed(err) from err

    def save(self, iteration: int, state: TrainState, meta: Mapping,
             metrics: Mapping[str, float] | None = None) -> bool:
        """Save an unreplicated ``state`` and JSON ``meta`` under ``iteration``; False when that
        step exists already (the loop saves an epoch end and the run's end once). An earlier
        save's error, or this one's, is raised as a :class:`RunError`."""
        self.check_errors()
        if iteration in self.manager.all_steps():
            return False
        ocp = self._ocp
        try:
            self.manager.save(int(iteration), args=ocp.args.Composite(
                state=ocp.args.StandardSave(jax.device_get(state)),
                meta=ocp.args.JsonSave(dict(meta))),
                metrics=None if metrics is None else {k: float(v) for k, v in metrics.items()})
        except OSError as err:
            raise self._save_failed(err) from err
        return True

    def restore(self, template: TrainState, step: int | None = None, *,
                check_meta: Callable[[dict, int], None] | None = None, quarantine: bool = False):
        """The latest readable checkpoint (or ``step``) as ``(state, meta, step)``; None if none.

        A checkpoint that cannot be read is reported (``logging.warning``) and the previous one
        tried; with ``quarantine`` it is moved aside first (see the module docstring).
        ``check_meta(meta, step)`` sees each candidate's meta before its state is read (and may
        raise, e.g. :class:`ConfigChangedError`). Raises
        :class:`ctmvs_jax.weights.WeightsMismatchError` when a readable checkpoint's tree or
        shapes do not fit ``template`` (another model configuration). Checkpoints of versions
        whose state carried an ``rng`` key restore too (the key is dropped).
        """
        ocp = self._ocp
        candidates = [step] if step is not None else sorted(self.manager.all_steps(), reverse=True)
        for candidate in candidates:
            try:
                saved = _tree(self.manager.item_metadata(candidate)["state"])
                if saved is None:
                    raise ValueError("no metadata")
                meta = dict(self.manager.restore(candidate, args=ocp.args.Composite(
                    meta=ocp.args.JsonRestore()))["meta"])
            except Exception as err:  # noqa: BLE001 - any unreadable checkpoint falls back
                self._unreadable(candidate, err, candidates, quarantine)
                continue
            if check_meta is not None:
                check_meta(meta, candidate)
            legacy = {k: v for k, v in saved.items() if k == "rng"} if isinstance(saved, Mapping) else {}
            current = {k: v for k, v in saved.items() if k != "rng"} if legacy else saved
            check_fit(current, template, f"checkpoint {self.directory / str(candidate)}",
                      what="the model and optimiser of this config")
            abstract = jax.tree.map(shape_spec, template)
            if legacy:  # restore into a dict with the old key, then drop it
                abstract = {f.name: getattr(abstract, f.name) for f in dataclasses.fields(abstract)}
                abstract["rng"] = jax.ShapeDtypeStruct(tuple(legacy["rng"].shape),
                                                       legacy["rng"].dtype)
            try:
                restored = self.manager.restore(candidate, args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract)))["state"]
            except Exception as err:  # noqa: BLE001
                self._unreadable(candidate, err, candidates, quarantine)
                continue
            if legacy:
                restored = template.replace(**{f.name: restored[f.name]
                                               for f in dataclasses.fields(template)})
            return restored, meta, candidate
        return None

    def quarantine(self, step: int) -> Path:
        """Move step ``step``'s folder to ``directory/corrupt-<step>[-n]`` (out of orbax's view:
        neither resumed from nor counted by retention) and return the new path. With several
        processes, process 0 moves it and all wait for that before re-reading the folder."""
        source = self.directory / str(step)
        target = self.directory / f"{CORRUPT_PREFIX}{step}"
        n = 1
        while target.exists():
            target, n = self.directory / f"{CORRUPT_PREFIX}{step}-{n}", n + 1
        if jax.process_index() == 0:
            os.replace(source, target)
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices(f"ctmvs_jax quarantine {step}")
        self.manager.reload()
        return target

    def _unreadable(self, step, err, candidates, quarantine: bool) -> None:
        older = [c for c in candidates if c < step]
        moved = ""
        if quarantine and (jax.process_count() > 1 or (self.directory / str(step)).exists()):
            moved = f"; moved to {self.quarantine(step)}"
        logger.warning("checkpoint %s is unreadable (%s: %s)%s; %s", self.directory / str(step),
                       type(err).__name__, str(err).splitlines()[0] if str(err) else "", moved,
                       f"falling back to step {older[0]}" if older else "no older checkpoint left")

    def wait(self) -> None:
        """Wait for the pending save; its error as a :class:`RunError`."""
        try:
            self.manager.wait_until_finished()
        except Exception as err:  # noqa: BLE001
            raise self._save_failed(err) from err
        self.check_errors()

    def close(self) -> None:
        try:
            self.wait()
        finally:
            self.manager.close()
