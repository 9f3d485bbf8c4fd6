"""The metrics of evaluated scans: each fused cloud against the GT its data set kind provides,
and the run's metric tables.

- :func:`cloud_metrics`: one scan's cloud by kind -- DTU scans with the official SampleSet
  (deferred to :func:`ctmvs_jax.metrics.evaluate_dtu_scans`, which runs them in parallel) or
  with only the GT cloud (:func:`evaluate_dtu_scan`, the bounding-box variant); T&T scenes with
  the toolbox's files beside the GT cloud through the official protocol (the trajectory from
  the written cams, ``{scene}_tnt_histograms.json``), otherwise the F-score alone.
- :func:`save_metric_tables`: ``metrics.{json,md}`` and ``depth_metrics.{json,md}``; an earlier
  run's tables that this run does not write are removed (:func:`remove_metric_tables`).

:mod:`ctmvs_jax.evaluation` runs these after fusion; they read only files (the cloud, the
written cams, the GT), so they also serve clouds made elsewhere.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ctmvs_jax import scene_outputs as so
from ctmvs_jax.atomic import write_json
from ctmvs_jax.config import Config

logger = logging.getLogger(__name__)

__all__ = ["dtu_scan_number", "evaluate_dtu_scan", "cloud_metrics", "histograms_path",
           "save_metric_tables", "remove_metric_tables", "METRIC_TABLES"]


def dtu_scan_number(scan: str) -> int | None:
    """``"scan23"`` -> 23; None for names that are not DTU scans."""
    match = re.fullmatch(r"scan(\d+)", scan)
    return int(match.group(1)) if match else None


def _has_sample_set(root: Path, scan: int) -> bool:
    return (root / "ObsMask" / f"ObsMask{scan}_10.mat").is_file()


def evaluate_dtu_scan(ply_path: str | os.PathLike, scan: int, gt_root: str | os.PathLike,
                      **kwargs) -> dict:
    """DTU metrics of one fused cloud.

    With the official SampleSet under ``gt_root`` (``ObsMask/ObsMask{scan}_10.mat``,
    ``Plane{scan}.mat``, ``Points/stl/stl{scan:03}_total.ply``) the official protocol
    (ObsMask, plane); with only the GT cloud ``Points/stl/stl{scan:03}_total.ply`` (the synthetic
    scenes) the bounding-box variant of :func:`ctmvs_jax.metrics.dtu_evaluate`.
    """
    from ctmvs_jax import metrics
    from ctmvs_jax.ply import read_ply

    gt_root = Path(gt_root)
    points = read_ply(ply_path)[0]
    gt = metrics.load_dtu_gt_points(gt_root, scan)
    if _has_sample_set(gt_root, scan):
        sample = metrics.load_dtu_sample_set(gt_root, scan)
        result = metrics.dtu_evaluate(points, gt, sample.obs_mask, sample.plane,
                                      sample.bounding_box, sample.resolution, **kwargs)
        result["protocol"] = "official (ObsMask, plane)"
    else:
        result = metrics.dtu_evaluate(points, gt, **kwargs)
        result["protocol"] = "bounding box of the GT (no ObsMask)"
    result["ply"] = os.fspath(ply_path)
    return result


def cloud_metrics(kind: str, scan: str, ply_path: Path, data_root: Path, gt_root: Path,
                   tnt_tau: float | None) -> tuple[str, Any, dict] | None:
    """Metrics of one fused cloud where GT exists: ``(family, key, result)`` or None.

    DTU scans with the official SampleSet are deferred (family ``"dtu_official"``, result
    ``{"scan": name}``) to :func:`ctmvs_jax.metrics.evaluate_dtu_scans`, which runs them in
    parallel. T&T: tau is ``tnt_tau`` or the toolbox's per-scene tau; the toolbox protocol runs
    where ``{scene}.json`` and ``{scene}_trans.txt`` lie beside the GT cloud.
    """
    from ctmvs_jax import metrics
    from ctmvs_jax.ply import read_ply

    number = dtu_scan_number(scan)
    if kind in ("dtu", "dtu_eval") and number is not None:
        if _has_sample_set(gt_root, number):
            return "dtu_official", number, {"scan": scan}
        if (gt_root / "Points" / "stl" / f"stl{number:03d}_total.ply").is_file():
            return "dtu", number, evaluate_dtu_scan(ply_path, number, gt_root)
        if gt_root != data_root:  # a GT folder was given: say why this scan has no metrics
            logger.warning("%s: no cloud metrics: no GT for scan %d under %s (expected "
                           "ObsMask/ObsMask%d_10.mat or Points/stl/stl%03d_total.ply)", scan,
                           number, gt_root.resolve(), number, number)
        return None
    gt_path = data_root / scan / f"{scan}.ply"
    if kind == "tnt" and gt_path.is_file():
        tau = tnt_tau if tnt_tau is not None else metrics.TNT_TRAINING_TAU.get(scan)
        if tau is None:
            logger.warning("%s: GT cloud %s found; pass tnt_tau (--tnt-tau) for the F-score",
                           scan, gt_path)
            return None
        tau_from = "tnt_tau" if tnt_tau is not None else "the toolbox's per-scene tau"
        if metrics.toolbox_files(gt_path.parent, scan) is not None:
            result = _tnt_toolbox_metrics(scan, ply_path, gt_path.parent, tau)
            return "tnt", scan, {**result, "tau_from": tau_from}
        score = metrics.tnt_fscore(read_ply(ply_path)[0], read_ply(gt_path)[0], tau=tau)
        return "tnt", scan, {**score._asdict(), "tau": tau, "tau_from": tau_from,
                             "protocol": "F-score only (no crop file / trans.txt: no crop, no "
                                         "alignment)"}
    return None


def _camera_centres(scan_dir: Path) -> np.ndarray | None:
    """Centres ``[V, 3]`` of the written cams (``cams/{vid:08}_cam.txt``, world-to-camera) of
    the views with depth maps, in view-id order; None if there are none."""
    views, extrinsics = so.written_extrinsics(scan_dir)
    if not views:
        return None
    from ctmvs_jax.data.cameras import camera_centers

    return camera_centers(extrinsics)


def histograms_path(out_dir: Path, scan: str) -> Path:
    return out_dir / f"{scan}_tnt_histograms.json"


def _tnt_toolbox_metrics(scan: str, ply_path: Path, gt_dir: Path, tau: float) -> dict:
    """The official T&T protocol (:func:`ctmvs_jax.metrics.evaluate_tnt_scene`) for one scene,
    our trajectory from the written cams of ``ply_path.parent / scan``; the cumulative
    histograms go to ``{scan}_tnt_histograms.json`` next to the cloud."""
    from ctmvs_jax import metrics
    from ctmvs_jax.ply import read_ply

    centres = _camera_centres(ply_path.parent / scan)
    result = metrics.evaluate_tnt_scene(read_ply(ply_path)[0], gt_dir, scan, tau, centres=centres)
    if "skipped" in result["alignment"]:
        logger.warning("%s: T&T trajectory alignment skipped, ICP starts from %s_trans.txt: %s",
                       scan, scan, result["alignment"])
    histograms = result.pop("histograms")
    hist_path = histograms_path(ply_path.parent, scan)
    write_json(hist_path, {"scene": scan, "tau": tau, "bins": "np.arange(0, 5 tau, tau / 100)",
                           "cum_source": "fraction of reconstructed points within each edge "
                                         "(precision side)",
                           "cum_target": "fraction of GT points (recall side)", **histograms})
    result["histograms_file"] = os.fspath(hist_path)
    logger.info("%s: T&T toolbox protocol (%s): precision %.4f, recall %.4f, F %.4f at tau %g",
                scan, result["alignment"], result["precision"], result["recall"],
                result["fscore"], tau)
    return result


def save_metric_tables(out_dir: Path, config: Config, families: Mapping[str, dict],
                        depth_results: Mapping[str, dict], tnt_tau: float | None) -> dict:
    from ctmvs_jax import metrics

    files = {}
    dtu = families.get("dtu", {})
    if dtu:
        files["metrics"] = metrics.save_results(
            out_dir, dtu, name="metrics", title=f"DTU point-cloud metrics ({config.name})")
    elif families.get("tnt"):
        files["metrics"] = metrics.save_results(
            out_dir, families["tnt"], name="metrics",
            title="Tanks and Temples F-score (tau: "
                  f"{'per scene' if tnt_tau is None else tnt_tau})")
    if depth_results:
        files["depth_metrics"] = metrics.save_results(
            out_dir, depth_results, name="depth_metrics", title="Depth-map errors against GT depth")
    remove_metric_tables(out_dir, [name for name in METRIC_TABLES if name not in files])
    return files


METRIC_TABLES = ("metrics", "depth_metrics")  # {name}.json / {name}.md under the output folder


def remove_metric_tables(out_dir: Path, names: Sequence[str]) -> None:
    """An earlier run's tables that this run does not write again would contradict it."""
    for name in names:
        for suffix in (".json", ".md"):
            (out_dir / f"{name}{suffix}").unlink(missing_ok=True)
