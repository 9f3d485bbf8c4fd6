"""The scene evaluation pipeline: scene -> depth maps -> fusion -> metrics.

- :func:`build_eval_dataset`: the evaluation loader of a data config (one resolution per scan).
- :func:`infer_scene`: every reference view of a scan through a
  :class:`~ctmvs_jax.predictor.Predictor` (samples loaded ahead by
  :class:`ctmvs_jax.data.Pipeline`), written in the official layout with a manifest
  (:mod:`ctmvs_jax.scene_outputs`). A scan is written into a staging folder and swapped in whole;
  a folder that already holds outputs is refused unless ``overwrite``.
- :func:`fuse_scene`: the written outputs read back, as the official ``filter_depth`` does, fused
  with :func:`ctmvs_jax.fusion.fuse`.
- :func:`scene_depth_metrics`: depth-map errors against GT depth; the clouds' metrics by data
  set kind and the metric tables come from :mod:`ctmvs_jax.scan_metrics` (DTU, T&T with the
  toolbox protocol; ``dtu_scan_number`` and ``evaluate_dtu_scan`` are re-exported here).
- :func:`run_evaluation`: all of it for every scan of a data set, with ``eval_summary.json``;
  ``run_inference=False`` reuses depth maps after :func:`ctmvs_jax.scene_outputs.verify_scan`
  and reports the provenance their manifests record.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import json
import logging
import os
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import jax
import numpy as np

from ctmvs_jax import scan_metrics
from ctmvs_jax import scene_outputs as so
from ctmvs_jax.scan_metrics import dtu_scan_number, evaluate_dtu_scan  # re-exported
from ctmvs_jax.atomic import write_json
from ctmvs_jax.config import Config, DataConfig, evaluation_config
from ctmvs_jax.data import io as mvs_io
from ctmvs_jax.predictor import Predictor

logger = logging.getLogger(__name__)

__all__ = [
    "EVAL_DATASETS", "SUMMARY_NAME", "UNRECORDED_WEIGHTS", "build_eval_dataset", "scan_indices",
    "scan_views", "infer_scene", "scene_depth_metrics", "compact_pairs", "fuse_scene",
    "dtu_scan_number",
    "ply_name_for", "evaluate_dtu_scan", "run_evaluation",
]

#: Data set kinds :func:`build_eval_dataset` can evaluate (``DataConfig.dataset``).
EVAL_DATASETS = ("dtu", "dtu_eval", "general", "tnt")
SUMMARY_NAME = "eval_summary.json"
#: The manifest's weights entry when the caller did not say where the weights came from.
UNRECORDED_WEIGHTS = {"checkpoint": None, "random_weights": None,
                      "note": "not recorded: infer_scene was given no weights provenance"}


def build_eval_dataset(data_config: DataConfig, scans: Sequence[str] | None = None):
    """The evaluation loader for ``data_config`` (one resolution per scan: ``fix_res``, which
    fusion needs).

    ``dtu`` / ``dtu_eval`` / ``general``: :class:`~ctmvs_jax.data.MVSEvalDataset`;
    ``tnt``: :class:`~ctmvs_jax.data.TanksAndTemplesDataset`; ``synthetic`` reads its scenes on
    disk as ``dtu`` (:func:`ctmvs_jax.config.evaluation_config`).
    """
    from ctmvs_jax.data import build_dataset

    root = Path(data_config.root)
    if not root.is_dir():
        raise FileNotFoundError(f"data folder not found: {root.resolve()}")
    if data_config.dataset == "synthetic":  # as ctmvs_jax.config.evaluation_config reads it
        data_config = dataclasses.replace(data_config, dataset="dtu")
    if data_config.dataset not in EVAL_DATASETS:
        raise ValueError(f"cannot evaluate data.dataset={data_config.dataset!r}: expected one of "
                         f"{EVAL_DATASETS} (a DTU-eval / general scene folder or T&T)")
    return build_dataset(data_config, "test", scans=None if scans is None else list(scans),
                         fix_res=True)


def scan_indices(dataset, scan: str) -> list[int]:
    """Indices of ``dataset``'s samples whose reference view belongs to ``scan``."""
    return [i for i, meta in enumerate(dataset.metas) if meta.scan == scan]


def scan_views(dataset, scan: str) -> list[int]:
    """The reference view ids of ``scan`` in ``dataset``, sorted."""
    return sorted({int(dataset.metas[i].view_ids[0]) for i in scan_indices(dataset, scan)})


class _Samples:
    """``dataset[indices[i]]`` as a map-style dataset (one scan's samples for the Pipeline)."""

    def __init__(self, dataset, indices: Sequence[int]):
        self.dataset, self.indices = dataset, list(indices)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict:
        return self.dataset[self.indices[i]]


def _valid_samples(batch: Mapping) -> list[dict]:
    """The rows of a Pipeline batch (``[devices, per_device, ...]`` leaves) marked valid."""
    flat = jax.tree.map(lambda a: np.reshape(a, (-1,) + np.shape(a)[2:]), dict(batch))
    valid = flat.pop("valid")
    return [jax.tree.map(lambda a, i=i: a[i], flat) for i in np.flatnonzero(valid)]


def infer_scene(predictor: Predictor, dataset, scan: str, out_dir: str | os.PathLike, *,
                weights: Mapping[str, Any] | None = None, digest: str | None = None,
                overwrite: bool = False, previews: bool = True, stage_previews: bool = False,
                gt_root: str | os.PathLike | None = None, progress: bool = True,
                load_workers: int = 2) -> dict:
    """Predict and write every reference view of ``scan`` under ``out_dir/scan``, with its
    manifest.

    Args:
      predictor: a :class:`~ctmvs_jax.predictor.Predictor`.
      dataset: an evaluation loader (:func:`build_eval_dataset`), one sample per reference view.
      scan: the scan / scene name (``dataset.metas[i].scan``).
      out_dir: the output root (the official ``--outdir``).
      weights: where the weights came from, for the manifest
        (:attr:`ctmvs_jax.weights.LoadedWeights.provenance`); default :data:`UNRECORDED_WEIGHTS`.
      digest: :func:`ctmvs_jax.scene_outputs.config_digest` of the run (default: of the model
        only).
      overwrite: replace outputs already in ``out_dir/scan`` (whole, at the end); without it such
        a folder is refused (:class:`~ctmvs_jax.scene_outputs.OutputsError`) before any work.
      previews / stage_previews: PNG previews (depth, product confidence, error) / also the
        three stage confidences.
      gt_root: where to look for GT depth (default ``dataset.root``); where found, error
        previews are drawn (metrics: :func:`scene_depth_metrics`).
      progress: a tqdm bar per scan.
      load_workers: threads loading samples ahead (0: in the main thread).
    Returns:
      a summary: views, resolution, seconds (load wait, predict, write, total), compile
      seconds, views with GT depth.
    """
    from tqdm import tqdm

    from ctmvs_jax.data import Pipeline

    indices = scan_indices(dataset, scan)
    if not indices:
        raise ValueError(f"infer_scene: the dataset has no reference views of scan {scan!r} "
                         f"(scans: {sorted({m.scan for m in dataset.metas})})")
    scan_dir = Path(out_dir) / scan
    so.refuse_input_folder(scan_dir, Path(dataset.root) / scan)
    if so.scan_is_used(scan_dir) and not overwrite:
        raise so.OutputsError(f"{scan_dir.resolve()} already holds depth maps of an earlier run; "
                              f"pass --overwrite to replace them, or choose another --out")
    stage = so.staging_dir(out_dir, scan)
    gt_root = Path(gt_root) if gt_root is not None else Path(dataset.root)
    seconds = dict(load=0.0, predict=0.0, write=0.0)
    compiled_before = dict(predictor.compile_seconds)
    records, with_gt, resolution = {}, 0, None
    start = time.perf_counter()
    pipe = Pipeline(_Samples(dataset, indices), batch_size_per_device=predictor.per_device_batch,
                    num_devices=predictor.num_devices, shuffle=False, drop_last=False,
                    num_workers=load_workers, prefetch=2)
    batches = iter(pipe)
    with contextlib.closing(batches), tqdm(total=len(indices), desc=scan, unit="view",
                                           disable=not progress) as bar:
        while True:
            t0 = time.perf_counter()
            batch = next(batches, None)
            if batch is None:
                break
            samples = _valid_samples(batch)
            t1 = time.perf_counter()
            predictions = predictor.predict(samples)
            t2 = time.perf_counter()
            for sample, pred in zip(samples, predictions):
                view = int(sample["view_ids"][0])
                resolution = list(pred.depth.shape)
                gt_path = so.gt_depth_path(gt_root, scan, view)
                gt = so.read_gt_depth(gt_path, pred.depth.shape) if gt_path else None
                records[view] = so.write_view(stage, view, sample, pred, previews=previews,
                                              stage_previews=stage_previews, gt=gt, scan=scan)
                with_gt += gt is not None
            t3 = time.perf_counter()
            seconds["load"] += t1 - t0
            seconds["predict"] += t2 - t1
            seconds["write"] += t3 - t2
            bar.update(len(samples))
    manifest = so.write_manifest(
        stage, scan=scan, weights=dict(weights or UNRECORDED_WEIGHTS),
        digest=digest or so.config_digest(predictor.model_config, DataConfig()),
        views=records, expected_views=scan_views(dataset, scan),
        settings={"model": dataclasses.asdict(predictor.model_config)})
    so.commit_scan(stage, scan_dir)
    seconds["total"] = time.perf_counter() - start
    new_compiles = {k: v for k, v in predictor.compile_seconds.items() if k not in compiled_before}
    views = list(records)
    return {
        "scan": scan, "views": views, "num_views": len(views), "resolution": resolution,
        "seconds": seconds, "compile_seconds": sum(new_compiles.values()),
        "seconds_per_view": seconds["total"] / len(views), "views_with_gt": with_gt,
        "manifest": os.fspath(scan_dir / so.MANIFEST_NAME), "complete": manifest["complete"],
    }


def scene_depth_metrics(scan_dir: str | os.PathLike, gt_root: str | os.PathLike,
                        scan: str | None = None) -> dict | None:
    """:func:`ctmvs_jax.metrics.depth_errors` of the written ``depth_est`` maps of one scan
    against the GT depth maps found by :func:`ctmvs_jax.scene_outputs.gt_depth_path` (all views
    pooled); None if no view has GT depth."""
    from ctmvs_jax.metrics import depth_errors

    scan_dir = Path(scan_dir)
    scan = scan or scan_dir.name
    preds, gts = [], []
    for view in so.written_views(scan_dir):
        gt_path = so.gt_depth_path(gt_root, scan, view)
        if gt_path is not None:
            preds.append(mvs_io.read_pfm(scan_dir / "depth_est" / f"{view:08d}.pfm")[0])
            gts.append(so.read_gt_depth(gt_path, preds[-1].shape))
    if not gts:
        return None
    result = depth_errors(np.stack(preds), np.stack(gts))
    result["views_with_gt"] = len(gts)
    return result


def compact_pairs(pairs: Sequence[tuple[int, Sequence[int]]],
                  views: Sequence[int]) -> list[tuple[int, list[int]]]:
    """``pairs`` (view ids) restricted to ``views`` (the views with outputs) and renumbered to
    their positions in ``views``; references left without a source are dropped."""
    row = {int(v): i for i, v in enumerate(views)}
    kept = [(row[ref], [row[s] for s in srcs if s in row]) for ref, srcs in pairs if ref in row]
    return [(ref, srcs) for ref, srcs in kept if srcs]


def fuse_scene(scan_dir: str | os.PathLike, pair_path: str | os.PathLike, fusion_config,
               ply_path: str | os.PathLike):
    """Fuse the written outputs of one scan into a coloured cloud, as ``filter_depth``.

    Reads the outputs back (:func:`ctmvs_jax.scene_outputs.load_scene_outputs`; the JPEG-decoded
    images colour the points), takes the view pairs from the *data's* ``pair.txt`` (restricted to
    views with outputs), runs :func:`ctmvs_jax.fusion.fuse` and writes the binary PLY at
    ``ply_path``, ``scan_dir/mask/{view:08}_{photo,geo,final}.png`` and
    ``scan_dir/fusion_summary.json`` (points kept per view) with
    :func:`ctmvs_jax.fusion.save_fusion`.

    Returns:
      the :class:`ctmvs_jax.fusion.FusionResult`.
    """
    from ctmvs_jax import fusion

    scan_dir, ply_path = Path(scan_dir), Path(ply_path)
    pairs = [(ref, list(srcs)) for ref, srcs, _ in mvs_io.read_pair(pair_path) if len(srcs)]
    if not pairs:
        raise ValueError(f"{Path(pair_path).resolve()}: no view has a source view")
    outputs = so.load_scene_outputs(scan_dir)
    pairs = compact_pairs(pairs, outputs.views)
    if not pairs:
        raise ValueError(f"fuse_scene({scan_dir.resolve()}): no reference view with outputs has "
                         f"a source view with outputs (pairs from {Path(pair_path).resolve()})")
    result = fusion.fuse(outputs.depths, outputs.confidences, outputs.images, outputs.intrinsics,
                         outputs.extrinsics, pairs, method=None, config=fusion_config)
    result = fusion.relabel_views(result, outputs.views)
    fusion.save_fusion(scan_dir, result, ply_name=os.path.relpath(ply_path, scan_dir))
    return result


def ply_name_for(scan: str, dataset_kind: str) -> str:
    """The official cloud name: ``mvsnet{NNN}_l3.ply`` for DTU scans, else ``{scan}.ply``."""
    from ctmvs_jax.metrics import dtu_ply_name

    number = dtu_scan_number(scan)
    if dataset_kind in ("dtu", "dtu_eval") and number is not None:
        return dtu_ply_name(number)
    return f"{scan}.ply"


def _prepare_outputs(out_dir: Path, dataset, scan_names: Sequence[str], *,
                     run_inference: bool, overwrite: bool) -> tuple[dict[str, dict], list[str]]:
    """Refuse a used folder (new inference without ``overwrite``) or an incomplete / mixed set
    (reuse), before any work. Returns the manifests of reused scans and the scans with
    outputs of an earlier run that this run replaces (:func:`_clear_replaced`)."""
    for scan in scan_names:
        so.refuse_input_folder(out_dir / scan, Path(dataset.root) / scan)
    if not run_inference:
        return {scan: so.verify_scan(out_dir / scan, scan_views(dataset, scan))
                for scan in scan_names}, []
    used = [scan for scan in scan_names if so.scan_is_used(out_dir / scan)]
    if (used or (out_dir / SUMMARY_NAME).is_file()) and not overwrite:
        what = f"depth maps of {', '.join(used)}" if used else SUMMARY_NAME
        raise so.OutputsError(f"{out_dir.resolve()} already holds {what} from an earlier run; "
                              f"pass --overwrite to replace them, --skip-inference to reuse "
                              f"them, or choose another --out")
    return {}, used


def _clear_replaced(out_dir: Path, used: Sequence[str], kind: str) -> None:
    """With ``overwrite``, once the inputs are checked: the earlier run's summary, metric tables
    and the clouds, logs and histograms of the ``used`` scans (no stale claims while the new run
    is under way; a run refused by its input check leaves them as they were)."""
    (out_dir / SUMMARY_NAME).unlink(missing_ok=True)
    scan_metrics.remove_metric_tables(out_dir, scan_metrics.METRIC_TABLES)
    for scan in used:
        ply_path = out_dir / ply_name_for(scan, kind)
        for path in (ply_path, ply_path.with_suffix(".log"),
                     scan_metrics.histograms_path(out_dir, scan)):
            path.unlink(missing_ok=True)


def _check_gt_depths(dataset, scan_names: Sequence[str]) -> None:
    """The header of every GT depth map the run reads (error previews, depth metrics) against
    its file size, before anything compiles (a truncated one stopped the run after inference)."""
    for scan in scan_names:
        for view in scan_views(dataset, scan):
            path = so.gt_depth_path(dataset.root, scan, view)
            if path is not None:
                mvs_io.pfm_shape(path, channels=1)


def _common(values: list):
    """The one value all scans share, ``"mixed"``, or None for no scans."""
    distinct = {json.dumps(v, sort_keys=True, default=str) for v in values}
    return values[0] if len(distinct) == 1 else ("mixed" if distinct else None)


def run_evaluation(config: Config, out_dir: str | os.PathLike, *, variables: Mapping | None,
                   fusion_config=None, scans: Sequence[str] | None = None,
                   run_inference: bool = True, run_fusion: bool = True, run_metrics: bool = True,
                   previews: bool = True, stage_previews: bool = False,
                   dtu_eval_root: str | os.PathLike | None = None, tnt_tau: float | None = None,
                   per_device_batch: int = 1, progress: bool = True,
                   extra_summary: Mapping | None = None, predictor: Predictor | None = None,
                   weights: Mapping[str, Any] | None = None, overwrite: bool = False) -> dict:
    """Inference, fusion and metrics for every scan of ``config.data`` (root, kind, lists).

    Writes, under ``out_dir``: per scan the official layout and its manifest
    (:func:`infer_scene`), the masks and ``fusion_summary.json`` (:func:`fuse_scene`); the clouds
    ``mvsnet{NNN}_l3.ply`` (DTU) or ``{scan}.ply``; ``metrics.json`` / ``metrics.md`` (DTU: the
    official protocol when ``dtu_eval_root`` holds the SampleSet, the bounding-box variant when
    only the GT clouds ``Points/stl`` exist -- by default looked for under the data root, as the
    synthetic scenes have them; T&T: against ``{scene}/{scene}.ply`` at ``tnt_tau``, default the
    toolbox's per-scene tau for the training scenes; with ``{scene}.json`` and
    ``{scene}_trans.txt`` beside it the official toolbox protocol -- crop, trajectory alignment
    with ``{scene}_COLMAP_SfM.log`` against the written cams, ICP -- and
    ``{scene}_tnt_histograms.json``; otherwise the F-score alone, unaligned and uncropped, and
    a histograms file of an earlier run is removed; so are an earlier run's metric tables that
    this run does not write, e.g. without GT or with ``run_metrics=False``), for T&T the camera log ``{scene}.log`` of
    the written cams beside the cloud (:func:`ctmvs_jax.scene_outputs.write_tnt_log`),
    ``depth_metrics.json`` / ``.md`` where GT depth maps exist, and ``eval_summary.json``
    (settings, provenance, timings, points per scan).

    Args:
      config: the preset after overrides; ``config.data.root`` is the data folder. Read through
        :func:`ctmvs_jax.config.evaluation_config`: ``eval.num_views``, where set, outranks
        ``data.num_views`` as the views per depth map.
      variables: the weights (None only with ``run_inference=False`` or a ``predictor``).
      fusion_config: a :class:`ctmvs_jax.fusion.FusionConfig` (required with ``run_fusion``).
      scans: scan names (default: the loader's list).
      predictor: a ready :class:`~ctmvs_jax.predictor.Predictor` to use instead of building one
        from ``variables`` (e.g. :meth:`Predictor.with_variables`: several weights, one compile).
      weights: the provenance of the weights, recorded in every manifest and the summary.
      overwrite: replace scans that already have outputs (each whole); without it a used
        ``out_dir`` is refused before any work. With ``run_inference=False`` the outputs are
        reused instead, after checking that each scan is one complete set
        (:func:`ctmvs_jax.scene_outputs.verify_scan`).
    Returns:
      the summary written to ``eval_summary.json``.
    Raises:
      :class:`ctmvs_jax.scene_outputs.OutputsError` for a used folder or an unusable set.
    """
    from ctmvs_jax import metrics

    config = evaluation_config(config)
    if dtu_eval_root and not Path(dtu_eval_root).is_dir():  # else: no metrics, silently
        raise FileNotFoundError(f"dtu_eval_root (--dtu-eval-root) not found: "
                                f"{Path(dtu_eval_root).resolve()} (expected DTU's SampleSet "
                                f"'MVS Data' folder: ObsMask/, Points/stl/)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dataset = build_eval_dataset(config.data, scans)
    data_root = Path(dataset.root)
    gt_root = Path(dtu_eval_root) if dtu_eval_root else data_root
    scan_names = list(dict.fromkeys(m.scan for m in dataset.metas))
    kind = config.data.dataset
    if run_fusion and fusion_config is None:
        raise ValueError("run_evaluation: fusion_config is required with run_fusion=True")
    reused, replaced = _prepare_outputs(out_dir, dataset, scan_names,
                                        run_inference=run_inference, overwrite=overwrite)
    if run_inference:  # every image, cam and pair file checked before anything compiles
        dataset.validate()
    if run_inference or run_metrics:  # and the GT depth maps read
        _check_gt_depths(dataset, scan_names)
    if run_inference and overwrite:
        _clear_replaced(out_dir, replaced, kind)
    digest = so.config_digest(config.model, config.data)
    if run_inference:
        provenance = {scan: {"weights": dict(weights or UNRECORDED_WEIGHTS),
                             "config_digest": digest} for scan in scan_names}
    else:
        provenance = {scan: {"weights": m["weights"], "config_digest": m["config_digest"],
                             "created": m["created"]} for scan, m in reused.items()}
    run_weights = _common([p["weights"] for p in provenance.values()])
    summary: dict[str, Any] = {
        "preset": config.name, "data_root": os.fspath(data_root.resolve()),
        "out_dir": os.fspath(out_dir.resolve()), "scans": scan_names,
        "model": dataclasses.asdict(config.model), "data": dataclasses.asdict(config.data),
        "fusion": None if fusion_config is None else dataclasses.asdict(fusion_config),
        "devices": [str(d) for d in jax.local_devices()], "reused_depth_maps": not run_inference,
        "checkpoint": (run_weights.get("checkpoint") if isinstance(run_weights, Mapping)
                       else run_weights),
        "random_weights": (run_weights.get("random_weights") if isinstance(run_weights, Mapping)
                           else run_weights),
        "config_digest": _common([p["config_digest"] for p in provenance.values()]),
        **dict(extra_summary or {}), "per_scan": {},
    }
    if not run_inference:
        predictor = None
    elif predictor is None:
        if variables is None:
            raise ValueError("run_evaluation: variables are required to run inference")
        predictor = Predictor(variables, config.model, per_device_batch=per_device_batch)
    families: dict[str, dict] = collections.defaultdict(dict)
    depth_results = {}
    for scan in scan_names:
        record: dict[str, Any] = {"provenance": provenance[scan]}
        if predictor is not None:
            record["inference"] = infer_scene(
                predictor, dataset, scan, out_dir, weights=provenance[scan]["weights"],
                digest=digest, overwrite=overwrite, previews=previews,
                stage_previews=stage_previews, progress=progress)
        if run_metrics:
            found = scene_depth_metrics(out_dir / scan, data_root, scan)
            if found is not None:
                record["depth_metrics"] = depth_results[scan] = found
        ply_path = out_dir / ply_name_for(scan, kind)
        if run_fusion or run_metrics:  # written again below where this run has them, else stale
            scan_metrics.histograms_path(out_dir, scan).unlink(missing_ok=True)
        if run_fusion:
            start = time.perf_counter()
            result = fuse_scene(out_dir / scan, data_root / scan / "pair.txt", fusion_config,
                                ply_path)
            record["fusion"] = {"seconds": time.perf_counter() - start, "ply": os.fspath(ply_path),
                                "total_points": result.summary["total_points"],
                                "points_per_view": result.summary["points_per_view"]}
            logger.info("%s: fused %d points into %s", scan, result.summary["total_points"],
                        ply_path)
            if kind == "tnt":  # the submission's camera log beside the cloud
                so.write_tnt_log(out_dir / scan, ply_path.with_suffix(".log"))
                record["fusion"]["log"] = os.fspath(ply_path.with_suffix(".log"))
        if run_metrics and ply_path.is_file():
            start = time.perf_counter()
            found = scan_metrics.cloud_metrics(kind, scan, ply_path, data_root, gt_root, tnt_tau)
            if found is not None:
                family, key, result = found
                families[family][key] = result
                if family != "dtu_official":
                    record["metrics"] = result
                    record["metrics_seconds"] = time.perf_counter() - start
        summary["per_scan"][scan] = record
    if families.get("dtu_official"):
        start = time.perf_counter()
        deferred = families.pop("dtu_official")
        official = metrics.evaluate_dtu_scans(out_dir, gt_root, scans=list(deferred),
                                              verbose=False)
        for number, result in official.items():
            result["protocol"] = "official (ObsMask, plane)"
            families["dtu"][number] = result
            summary["per_scan"][deferred[number]["scan"]]["metrics"] = result
        summary["official_metrics_seconds"] = time.perf_counter() - start
    summary["metrics_files"] = scan_metrics.save_metric_tables(out_dir, config, families, depth_results,
                                                   tnt_tau)
    if families.get("dtu"):
        summary["dtu_mean"] = metrics.mean_dtu_results(families["dtu"])
    if predictor is not None:
        summary["compile_seconds"] = {"x".join(map(str, k)): v
                                      for k, v in predictor.compile_seconds.items()}
    write_json(out_dir / SUMMARY_NAME, summary)
    return summary
