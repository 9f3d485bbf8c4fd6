"""The out-of-the-box demo: a generated scene, the shipped checkpoint, fusion, metrics, pictures.

``python eval.py --demo`` calls :func:`run_demo`. The pieces are usable on their own (the
quickstart notebook does):

- :data:`DEMO_CHECKPOINT`: the weights that ship in the package, an official-name state_dict
  ``.npz`` of the full CT-MVSNet trained by this project's ``train.py`` on synthetic scenes
  (``python train.py --preset synthetic ...``), its BatchNorm statistics re-estimated at the
  evaluation's setting (``python -m ctmvs_jax.cli.recalibrate``); the README ("The shipped
  checkpoint") gives the commands, ``docs/training.md`` the steps, time and validation error.
  :func:`demo_checkpoint` returns its path or says how to make it.
- :func:`make_demo_scene`: a synthetic scene in the DTU-eval layout with GT depth maps and the
  GT cloud, from a seed that the training scenes never use.
- :func:`demo_config`: the config the demo evaluates such scenes with.
- :func:`export_checkpoint`: a ``train.py`` run folder -> the shipped ``.npz``.
- :func:`run_demo`: evaluate the scene with the shipped weights and, for comparison, with the same
  network untrained; writes ``demo_comparison.{json,md}``.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Mapping

import numpy as np

DEMO_CHECKPOINT = Path(__file__).resolve().parent / "assets" / "ctmvsnet_synthetic.npz"
# The demo scene's seed; train.py's generated training / validation scenes use seeds 101...
DEMO_SEED = 1
DEMO_HEIGHT, DEMO_WIDTH, DEMO_VIEWS = 128, 160, 7
# Metrics shown side by side (key in the eval summary record -> label).
COMPARED = (("depth_metrics", "abs_err", "depth abs error (mm)"),
            ("depth_metrics", "abs_err_median", "depth median abs error (mm)"),
            ("depth_metrics", "within_2", "depth within 2 mm (%)"),
            ("depth_metrics", "within_4", "depth within 4 mm (%)"),
            ("depth_metrics", "within_8", "depth within 8 mm (%)"),
            ("metrics", "accuracy", "cloud accuracy (mm)"),
            ("metrics", "completeness", "cloud completeness (mm)"),
            ("metrics", "overall", "cloud overall (mm)"),
            ("fusion", "total_points", "fused points"))

__all__ = ["DEMO_CHECKPOINT", "DEMO_SEED", "DEMO_RENDERERS", "demo_checkpoint", "make_demo_scene", "demo_config",
           "export_checkpoint", "compare_runs", "gt_depth_cloud", "run_demo"]


def demo_checkpoint() -> Path:
    """The shipped checkpoint's path; ``FileNotFoundError`` saying how to rebuild it if absent."""
    if not DEMO_CHECKPOINT.is_file():
        raise FileNotFoundError(
            f"the shipped demo checkpoint {DEMO_CHECKPOINT} is missing (a partial checkout?). "
            f"Rebuild it: python train.py --preset synthetic --data runs/synthetic_data "
            f"--generate-synthetic --workdir runs/demo_train && python -m ctmvs_jax.demo "
            f"export runs/demo_train/checkpoints")
    return DEMO_CHECKPOINT


DEMO_RENDERERS = ("analytic", "mesh")


def make_demo_scene(root: str | os.PathLike, seed: int = DEMO_SEED, height: int = DEMO_HEIGHT,
                    width: int = DEMO_WIDTH, num_views: int = DEMO_VIEWS,
                    renderer: str = "analytic") -> Path:
    """A synthetic scene in the DTU-eval layout under ``root`` (``scan{seed}``, GT cloud in
    ``Points/stl``) plus its GT depth maps ``scan{seed}/depth_gt/{vid:08}.pfm``. Returns ``root``.

    ``renderer``: ``"analytic"``, the training stream's kind of scene
    (:mod:`ctmvs_jax.data.synthetic`), or ``"mesh"``, the second, independent renderer's
    (:mod:`ctmvs_jax.data.mesh_scenes`), which no training run sees."""
    if renderer == "mesh":
        from ctmvs_jax.data.mesh_scenes import make_mesh_scene

        scene = make_mesh_scene(seed, height, width, num_views)
    elif renderer == "analytic":
        from ctmvs_jax.data import synthetic

        scene = synthetic.generate_scene(seed, height=height, width=width, num_views=num_views)
    else:
        raise ValueError(f"make_demo_scene: renderer must be one of {', '.join(DEMO_RENDERERS)}, "
                         f"got {renderer!r}")
    from ctmvs_jax.data.layouts import write_dtu_eval_layout

    return write_dtu_eval_layout(Path(root), [scene], depth_gt=True)


def export_checkpoint(checkpoint: str | os.PathLike, out: str | os.PathLike = DEMO_CHECKPOINT,
                      model_config=None) -> Path:
    """Write the variables of a ``train.py`` checkpoint (a run's ``checkpoints`` folder = its
    latest step, or one ``<step>`` folder) as an official-name state_dict ``.npz`` (atomic)."""
    from ctmvs_jax import weights
    from ctmvs_jax.config import get_preset

    model_config = model_config or get_preset("synthetic").model
    weights.save_variables_npz(out, weights.load_variables(checkpoint, model_config))
    return Path(out)


def _pick(record: Mapping, section: str, key: str):
    """A metric as a float, None where it does not exist (e.g. cloud metrics of an empty cloud)."""
    value = record.get(section, {}).get(key)
    return None if value is None or not np.isfinite(float(value)) else float(value)


def compare_runs(trained: Mapping, untrained: Mapping, scan: str,
                 gt_depth: Mapping | None = None) -> dict[str, dict]:
    """``{label: {"trained", "untrained"[, "gt_depth"]}}`` of :data:`COMPARED` from two eval
    summaries (and the GT-depth fusion record of :func:`gt_depth_cloud`)."""
    rows = {}
    for section, key, label in COMPARED:
        rows[label] = {"trained": _pick(trained["per_scan"][scan], section, key),
                       "untrained": _pick(untrained["per_scan"][scan], section, key)}
        if gt_depth is not None:
            rows[label]["gt_depth"] = _pick(gt_depth, section, key)
    return rows


COLUMNS = (("trained", "shipped checkpoint"), ("untrained", "untrained"),
           ("gt_depth", "GT depth maps, same fusion"))


def _comparison_markdown(rows: Mapping[str, Mapping], scan: str, size: str = "") -> str:
    columns = [(k, label) for k, label in COLUMNS if any(k in v for v in rows.values())]
    lines = [f"# Demo on {scan}{f' ({size})' if size else ''}: shipped checkpoint vs the same "
             f"network untrained vs the GT depth maps through the same fusion", "",
             "| metric | " + " | ".join(label for _, label in columns) + " |",
             "|---|" + "---:|" * len(columns)]

    def cell(value):
        return "n/a" if value is None else f"{value:.4g}"

    for label, values in rows.items():
        lines.append(f"| {label} | " + " | ".join(cell(values.get(k)) for k, _ in columns) + " |")
    return "\n".join(lines) + "\n"


def gt_depth_cloud(data_root: str | os.PathLike, scan: str, fusion_config,
                   out_dir: str | os.PathLike) -> dict:
    """The scene's GT depth maps (``scan/depth_gt``, confidence 1) through ``fusion_config``'s
    fusion and the same DTU-style cloud metrics: the reference point of what a perfect network
    would reach with this fusion. Writes ``out_dir/{scan}.ply``; returns ``{"metrics": {...},
    "fusion": {"total_points": n}}``."""
    from ctmvs_jax import fusion
    from ctmvs_jax.data import io as mvs_io
    from ctmvs_jax.evaluation import dtu_scan_number, evaluate_dtu_scan
    from ctmvs_jax.ply import write_ply

    scan_dir = Path(data_root) / scan
    pairs = [(ref, list(srcs)) for ref, srcs, _ in mvs_io.read_pair(scan_dir / "pair.txt")
             if len(srcs)]
    views = sorted({v for ref, srcs in pairs for v in [ref, *srcs]})
    cams = [mvs_io.read_cam(scan_dir / "cams" / f"{v:08d}_cam.txt") for v in views]
    depths = np.stack([mvs_io.read_pfm(scan_dir / "depth_gt" / f"{v:08d}.pfm")[0] for v in views])
    images = np.stack([mvs_io.read_image(next((scan_dir / "images").glob(f"{v:08d}.*")))
                       for v in views])
    index = {v: i for i, v in enumerate(views)}
    pairs = [(index[ref], [index[s] for s in srcs]) for ref, srcs in pairs]
    result = fusion.fuse(depths, np.ones_like(depths), images,
                         np.stack([c.intrinsic for c in cams]),
                         np.stack([c.extrinsic for c in cams]), pairs, method=None,
                         config=fusion_config)
    ply = Path(out_dir) / f"{scan}.ply"
    write_ply(ply, result.points, result.colors)
    metrics = evaluate_dtu_scan(ply, dtu_scan_number(scan), data_root)
    return {"metrics": metrics, "fusion": {"total_points": int(len(result.points))}}


def demo_config(data_root: str | os.PathLike, height: int = DEMO_HEIGHT, width: int = DEMO_WIDTH,
                overrides: list[str] | None = None, fusion: str | None = None):
    """The demo's evaluation config for scenes under ``data_root`` written by
    :func:`make_demo_scene` at ``height x width``: the ``synthetic`` preset, ``fusion``'s official
    thresholds if given, ``overrides`` (``section.field=value``), read through
    :func:`ctmvs_jax.config.evaluation_config`."""
    from ctmvs_jax.config import evaluation_config, fusion_preset, get_preset
    from ctmvs_jax.overrides import apply_overrides

    config = get_preset("synthetic")
    if fusion is not None:
        config = dataclasses.replace(config, fusion=fusion_preset(fusion))
    config = apply_overrides(config, list(overrides or []))
    return evaluation_config(dataclasses.replace(config, data=dataclasses.replace(
        config.data, root=str(data_root), max_h=height, max_w=width)))


def run_demo(out_dir: str | os.PathLike, checkpoint: str | os.PathLike | None = None,
             overrides: list[str] | None = None, *, compare_untrained: bool = True,
             progress: bool = True, fusion: str | None = None, overwrite: bool = False,
             height: int = DEMO_HEIGHT, width: int = DEMO_WIDTH,
             renderer: str = "analytic") -> dict:
    """Generate the demo scene (``height x width``, ``renderer``: :func:`make_demo_scene`) into
    ``out_dir/data`` and evaluate it into ``out_dir``.

    ``synthetic`` preset (``overrides``: ``section.field=value``, :mod:`ctmvs_jax.overrides`), its
    fusion (normal) or ``fusion``'s official thresholds, depth metrics against the GT depth maps and
    DTU-style cloud metrics against the GT cloud. ``checkpoint`` defaults to the shipped one.
    With ``compare_untrained`` the same network with fresh (untrained) weights is evaluated into
    ``out_dir/untrained``, the scene's GT depth maps are fused the same way
    (:func:`gt_depth_cloud`, into ``out_dir/gt_depth``), and ``out_dir/demo_comparison.{json,md}``
    put the three side by side.
    A folder that holds an earlier run is refused unless ``overwrite``
    (:func:`ctmvs_jax.evaluation.run_evaluation`).

    Returns:
      the trained run's eval summary, with ``"comparison"`` added when compared.
    """
    from ctmvs_jax import weights
    from ctmvs_jax.atomic import atomic_write_bytes, write_json
    from ctmvs_jax.evaluation import SUMMARY_NAME, run_evaluation
    from ctmvs_jax.predictor import Predictor
    from ctmvs_jax.scene_outputs import OutputsError, scan_is_used

    out_dir = Path(out_dir)
    scan = f"scan{DEMO_SEED}"
    if not overwrite and (scan_is_used(out_dir / scan) or (out_dir / SUMMARY_NAME).is_file()):
        # before the scene is written into out_dir/data (eval's own refusal came after it)
        raise OutputsError(f"{out_dir.resolve()} already holds an earlier run; pass --overwrite "
                           f"to replace it, or choose another --out")
    data = make_demo_scene(out_dir / "data", height=height, width=width, renderer=renderer)
    config = demo_config(data, height, width, overrides, fusion)
    fusion_config = config.fusion
    checkpoint = Path(checkpoint) if checkpoint is not None else demo_checkpoint()

    def evaluate(predictor, folder: Path, label: str, provenance: dict) -> dict:
        return run_evaluation(
            config, folder, variables=None, predictor=predictor, fusion_config=fusion_config,
            scans=[scan], progress=progress, extra_summary={"weights": label},
            weights=provenance, overwrite=overwrite)

    loaded = weights.read_weights(checkpoint, config.model)
    predictor = Predictor(loaded.variables, config.model)
    summary = evaluate(predictor, out_dir, str(checkpoint), loaded.provenance)
    if not compare_untrained:
        return summary
    # The same compiled network with fresh weights (PyTorch's default initialisation).
    seed = config.train.seed
    untrained_predictor = predictor.with_variables(weights.random_variables(config.model, seed))
    untrained = evaluate(untrained_predictor, out_dir / "untrained",
                         "untrained (PyTorch-default initialisation)",
                         {"checkpoint": None, "random_weights": True, "seed": seed})
    gt = gt_depth_cloud(data, scan, fusion_config, out_dir / "gt_depth")
    rows = compare_runs(summary, untrained, scan, gt)
    write_json(out_dir / "demo_comparison.json", rows)
    setting = (f"{height}x{width}, {config.data.num_views} views per depth map"
               f"{', the mesh renderer' if renderer == 'mesh' else ''}")
    atomic_write_bytes(out_dir / "demo_comparison.md",
                       _comparison_markdown(rows, scan, setting).encode())
    summary["comparison"] = rows
    return summary


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m ctmvs_jax.demo",
                                     description="Export a train.py checkpoint as the demo weights.")
    sub = parser.add_subparsers(dest="command", required=True)
    export = sub.add_parser("export", help="train.py checkpoint folder -> state_dict .npz")
    export.add_argument("checkpoint", type=Path)
    export.add_argument("--out", type=Path, default=DEMO_CHECKPOINT)
    args = parser.parse_args(argv)
    path = export_checkpoint(args.checkpoint, args.out)
    print(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MiB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
