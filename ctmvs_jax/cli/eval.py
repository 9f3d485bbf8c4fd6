"""``eval.py`` / ``ctmvs-eval``: depth maps -> fused point clouds -> metrics, as the official
``test.py`` (:mod:`ctmvs_jax.evaluation`).

Usage::

    python eval.py --preset dtu --data /data/dtu_test --checkpoint model_dtu.ckpt --out outputs/dtu
    python eval.py --preset tnt --data /data/TankandTemples --checkpoint model_bld.ckpt \\
        --out outputs/tnt
    python eval.py --preset synthetic --data /tmp/syn --scans scan1 --out outputs/syn \\
        --set "model.ndepths=(16,8,8)" eval.num_views=3 fusion.thres_view=2
    python eval.py --demo --out outputs/demo         # a generated scene, end to end

Writes under ``--out``: ``{scan}/depth_est/{vid:08}.pfm``, ``{scan}/confidence/{vid:08}.pfm``,
``{scan}/cams/``, ``{scan}/images/`` and PNG previews (the official layout), ``{scan}/mask/`` and
``{scan}/fusion_summary.json``, the cloud ``mvsnet{NNN}_l3.ply`` (DTU) or ``{scene}.ply`` (T&T:
with the submission's camera log ``{scene}.log``),
``metrics.json`` / ``metrics.md`` where GT exists (DTU SampleSet via ``--dtu-eval-root``, or the
``Points/stl`` GT clouds of the synthetic scenes under the data root), ``depth_metrics.json`` /
``.md`` where GT depth maps exist (``{scan}/depth_gt/{vid:08}.pfm``), and ``eval_summary.json``.

Settings: ``--set section.field=value`` for the ``model``, ``data``, ``fusion`` and ``eval``
sections (listed below). The fusion method and its thresholds come from the preset (dtu: gipuma,
tnt: dynamic, others: normal; ``ctmvs_jax.config.fusion_preset``); ``--fusion METHOD`` takes
that method's official thresholds instead. The older spelling without ``--set`` (``eval.py ...
fusion.thres_view=2``) still works. Views per depth map: ``eval.num_views`` where set (the
synthetic preset: 5, DTU's test setting), else ``data.num_views``.

Each scan also gets ``{scan}/manifest.json``: the weights (path with SHA-256 or orbax step, or
random and the seed), a digest of the settings, and every view with the hash of its depth map. A
used ``--out`` is refused unless ``--overwrite`` (each scan replaced whole: written aside, then
swapped in); ``--skip-inference`` refuses scans whose depth maps are incomplete or from several
runs, and reports the manifests' provenance in ``eval_summary.json``.

Without ``--checkpoint`` the weights are RANDOM (loudly warned): only for smoke tests / timing.
``--demo`` uses the checkpoint that ships in the package (``ctmvs_jax.demo.DEMO_CHECKPOINT``).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import warnings
from pathlib import Path

from ctmvs_jax.cli.common import (add_cache_arguments, add_set_argument, apply_cache_arguments,
                                  config_epilog, parse_height_width, peek_preset, report_error)
from ctmvs_jax.config import (EVAL_PRESETS, METHODS, Config, evaluation_config, fusion_preset,
                              get_preset)
from ctmvs_jax.demo import DEMO_RENDERERS
from ctmvs_jax.overrides import apply_overrides

PROG = "eval.py"
DEFAULT_PRESET = "dtu"
SECTIONS = ("model", "data", "fusion", "eval")

logger = logging.getLogger("eval")

__all__ = ["build_parser", "build_config", "resolve_scans", "load_weights", "check_out_dir", "evaluate",
           "run_demo", "report", "main"]


def build_parser(preset: str = DEFAULT_PRESET) -> argparse.ArgumentParser:
    """The parser; ``--help`` lists the config fields with ``preset``'s values."""
    details = __doc__.split("\n\n", 1)[1]
    p = argparse.ArgumentParser(
        prog=PROG, description="Evaluate CT-MVSNet: depth maps -> fused point clouds -> metrics, "
                               "as the official test.py.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=config_epilog(preset, SECTIONS, details))
    p.add_argument("legacy_overrides", nargs="*", metavar="section.field=value",
                   help="the older spelling of --set section.field=value")
    p.add_argument("--preset", choices=EVAL_PRESETS, default=DEFAULT_PRESET)
    add_set_argument(p)
    p.add_argument("--data", type=Path, help="data root (DTU-eval / general scene folder, or T&T)")
    p.add_argument("--scans", nargs="+", help="scan / scene names (default: the data's list)")
    p.add_argument("--scan-list", type=Path, help="file with one scan name per line")
    p.add_argument("--checkpoint", type=Path,
                   help="official .ckpt, state_dict .npz, Flax msgpack or orbax directory")
    p.add_argument("--out", type=Path, help="output folder (default outputs/<preset>)")
    p.add_argument("--fusion", choices=METHODS,
                   help="fusion method with its official thresholds (default: the preset's)")
    p.add_argument("--no-fusion", action="store_true", help="stop after the depth maps")
    p.add_argument("--no-metrics", action="store_true", help="skip the point-cloud metrics")
    p.add_argument("--skip-inference", action="store_true",
                   help="reuse depth maps already in --out (fusion / metrics only); refused "
                        "unless each scan is one complete set of one run (its manifest.json)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the outputs of an earlier run in --out (each scan whole); "
                        "without it a used --out is refused")
    p.add_argument("--no-previews", action="store_true", help="no PNG previews (eval.previews)")
    p.add_argument("--stage-previews", action="store_true",
                   help="also preview the three stage confidences (eval.stage_previews)")
    p.add_argument("--dtu-eval-root", type=Path,
                   help="DTU SampleSet 'MVS Data' folder (ObsMask/, Points/stl/) for the official "
                        "metrics (default: the data root, if it holds Points/stl)")
    p.add_argument("--tnt-tau", type=float,
                   help="T&T F-score threshold (eval.tnt_tau; needs {scene}/{scene}.ply; default "
                        "for the training scenes: the toolbox's per-scene tau; with "
                        "{scene}.json + {scene}_trans.txt the official toolbox protocol)")
    p.add_argument("--batch-per-device", type=int,
                   help="reference views per device (eval.batch_per_device)")
    p.add_argument("--seed", type=int,
                   help="seed of the random weights without a checkpoint (eval.random_seed)")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bars")
    p.add_argument("--demo", action="store_true",
                   help="generate a synthetic scene into --out and evaluate it with the shipped "
                        "checkpoint and, for comparison, untrained (ctmvs_jax.demo)")
    p.add_argument("--no-compare", action="store_true",
                   help="--demo: skip the untrained comparison run")
    p.add_argument("--demo-size", default="128x160", metavar="HxW",
                   help="--demo: the generated scene's image size (default 128x160; the shipped "
                        "weights hold up to 512x640, see docs/training.md, \"Image size\")")
    p.add_argument("--demo-renderer", default="analytic", choices=DEMO_RENDERERS,
                   help="--demo: the training stream's kind of scene (default) or one of the "
                        "second, independent renderer (meshes, shadows, highlights; "
                        "ctmvs_jax.data.mesh_scenes), which no training run sees")
    add_cache_arguments(p)
    return p


def _overrides(args) -> list[str]:
    """The flags' fields, then the older positional spelling, then ``--set`` (last wins)."""
    flags = [("eval.tnt_tau", args.tnt_tau), ("eval.batch_per_device", args.batch_per_device),
             ("eval.random_seed", args.seed)]
    items = [f"{key}={value}" for key, value in flags if value is not None]
    if args.no_previews:
        items.append("eval.previews=false")
    if args.stage_previews:
        items.append("eval.stage_previews=true")
    return items + list(args.legacy_overrides) + list(args.overrides)


def _check_scans(args) -> None:
    """``--scans a b model.x=1`` gives the override to ``--scans``: say how to write it."""
    for name in args.scans or ():
        if "=" in name:
            raise ValueError(f"--scans got {name!r}, which is not a scan name: write overrides "
                             f"as --set {name}")


def build_config(args) -> Config:
    """The preset; ``--fusion``'s official thresholds; the flags, then the overrides."""
    _check_scans(args)
    config = get_preset(args.preset)
    if args.fusion is not None:
        config = dataclasses.replace(config, fusion=fusion_preset(args.fusion, config.data.dataset))
    config = apply_overrides(config, _overrides(args))
    if args.data is not None:
        config = dataclasses.replace(config, data=dataclasses.replace(config.data,
                                                                      root=str(args.data)))
    return evaluation_config(config)


def resolve_scans(args, data_config) -> list[str] | None:
    """``--scans``, ``--scan-list``, ``data.test_list``, ``ROOT/test.txt`` (DTU-eval / general:
    the synthetic layouts write it) or ``ROOT/{data.tnt_split}.txt`` (T&T), every scan folder
    with a ``pair.txt`` for ``general``; None = the loader's packaged list. ``ValueError`` for a
    ``ROOT`` that is itself a scene folder (holds ``pair.txt``) or a ``general`` root without
    scene folders."""
    from ctmvs_jax.data import io as mvs_io

    if args.scans:
        return list(args.scans)
    if args.scan_list:
        return mvs_io.read_list(mvs_io.require_file(args.scan_list, "scan list"))
    if data_config.test_list:
        return mvs_io.read_list(mvs_io.require_file(data_config.test_list, "scan list"))
    root = Path(data_config.root)
    listed = root / (f"{data_config.tnt_split}.txt" if data_config.dataset == "tnt" else "test.txt")
    if listed.is_file():
        return mvs_io.read_list(listed)
    if (root / "pair.txt").is_file():
        raise ValueError(f"--data {root.resolve()}: holds a pair.txt itself, so it is one scene "
                         f"folder; pass the folder above it (--data {root.resolve().parent}), "
                         f"where each scene is a folder <name>/{{images,cams,pair.txt}}")
    if data_config.dataset == "general":
        scans = sorted(p.name for p in root.iterdir() if (p / "pair.txt").is_file())
        if not scans:
            raise ValueError(f"--data {root.resolve()}: no scene folders found: expected "
                             f"<name>/pair.txt (with <name>/images, <name>/cams) in it, or a "
                             f"test.txt listing them")
        return scans
    return None


def load_weights(checkpoint: Path | None, model_config, seed: int = 0):
    """The checkpoint's :class:`ctmvs_jax.weights.LoadedWeights` (variables and provenance);
    without one, random weights and a loud warning."""
    from ctmvs_jax import weights

    if checkpoint is not None:
        return weights.read_weights(checkpoint, model_config)
    banner = ("NO CHECKPOINT GIVEN: running with RANDOM weights (seed %d). Depth maps, fused "
              "clouds and metrics are meaningless; pass --checkpoint for real results." % seed)
    warnings.warn(banner, stacklevel=2)
    print("\n" + "!" * 100 + "\n!!! " + banner + "\n" + "!" * 100 + "\n", file=sys.stderr)
    return weights.LoadedWeights(weights.random_variables(model_config, seed),
                                 {"checkpoint": None, "random_weights": True, "seed": seed})


def check_out_dir(out: Path) -> None:
    """``--out`` is a folder (or can be made one) that this user can write; ``ValueError``
    otherwise (before anything is loaded or compiled)."""
    import os

    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out.resolve()}: exists and is not a folder; pass a folder")
    parent = out
    while not parent.exists():
        parent = parent.parent
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"--out {out.resolve()}: {parent.resolve()} is not writable; pass a "
                         f"folder you can write")


def evaluate(args, config: Config) -> dict:
    """Weights and :func:`ctmvs_jax.evaluation.run_evaluation` of a built ``config``."""
    from ctmvs_jax.evaluation import run_evaluation

    if args.data is None:
        raise ValueError("--data ROOT is required (or --demo)")
    if not args.data.is_dir():
        raise FileNotFoundError(f"data folder not found: {args.data.resolve()}")
    if args.skip_inference and args.overwrite:
        raise ValueError("--skip-inference reuses the depth maps in --out; --overwrite replaces "
                         "them: pass one of the two")
    out = args.out or Path("outputs") / args.preset
    check_out_dir(out)
    loaded = None
    if not args.skip_inference:
        loaded = load_weights(args.checkpoint, config.model, config.eval.random_seed)
    settings = config.eval
    return run_evaluation(
        config, out, variables=None if loaded is None else loaded.variables,
        weights=None if loaded is None else loaded.provenance, overwrite=args.overwrite,
        fusion_config=config.fusion,
        scans=resolve_scans(args, config.data), run_inference=not args.skip_inference,
        run_fusion=not args.no_fusion, run_metrics=not args.no_metrics,
        previews=settings.previews, stage_previews=settings.stage_previews,
        dtu_eval_root=args.dtu_eval_root, tnt_tau=settings.tnt_tau,
        per_device_batch=settings.batch_per_device, progress=not args.no_progress,
        extra_summary={"overrides": _overrides(args)})


def run_demo(out_dir: Path, checkpoint: Path | None = None, overrides: list[str] | None = None,
             progress: bool = True, compare_untrained: bool = True,
             overwrite: bool = False, size: str = "128x160", renderer: str = "analytic") -> dict:
    """Hook for ``--demo`` (:func:`ctmvs_jax.demo.run_demo`): a generated scene evaluated with
    the shipped checkpoint (or ``checkpoint``), and with the same network untrained."""
    from ctmvs_jax.demo import run_demo as demo

    height, width = parse_height_width(size, "--demo-size")
    return demo(out_dir, checkpoint, overrides, compare_untrained=compare_untrained,
                progress=progress, overwrite=overwrite, height=height, width=width,
                renderer=renderer)


def report(summary: dict) -> None:
    """One line per scan (views, points, cloud metrics) and the comparison table of ``--demo``."""
    for scan, record in summary["per_scan"].items():
        parts = [scan]
        if "inference" in record:
            inf = record["inference"]
            parts.append(f"{inf['num_views']} views in {inf['seconds']['total']:.1f} s")
        if "fusion" in record:
            parts.append(f"{record['fusion']['total_points']} points -> {record['fusion']['ply']}"
                         + (f" + {record['fusion']['log']}" if "log" in record["fusion"] else ""))
        if "metrics" in record and "overall" in record["metrics"]:
            m = record["metrics"]
            parts.append(f"acc {m['accuracy']:.3f} comp {m['completeness']:.3f} "
                         f"overall {m['overall']:.3f}")
        print(" | ".join(parts))
    for name, paths in summary.get("metrics_files", {}).items():
        print(f"{name}: {', '.join(paths)}")
    if "comparison" in summary:
        print(f"{'metric':<30} {'trained':>12} {'untrained':>12}")
        for label, values in summary["comparison"].items():
            cells = ["n/a" if v is None else f"{v:.4g}" for v in values.values()]
            print(f"{label:<30} {cells[0]:>12} {cells[1]:>12}")


def main(argv: list[str] | None = None) -> int:
    """Parse and evaluate (or ``--demo``); ``0`` when done, ``2`` on a user error."""
    args = build_parser(peek_preset(argv, DEFAULT_PRESET, EVAL_PRESETS)).parse_intermixed_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    for name in ("ctmvs_jax", "eval"):
        logging.getLogger(name).setLevel(logging.INFO)
    try:
        apply_cache_arguments(args, workload="inference")
        if args.demo:
            _check_scans(args)
            summary = run_demo(args.out or Path("outputs/demo"), args.checkpoint,
                               list(args.legacy_overrides) + list(args.overrides),
                               progress=not args.no_progress,
                               compare_untrained=not args.no_compare, overwrite=args.overwrite,
                               size=args.demo_size, renderer=args.demo_renderer)
        else:
            summary = evaluate(args, build_config(args))
    except (OSError, ImportError, ValueError) as err:  # OSError: unwritable --out, disk full
        return report_error(PROG, err)
    report(summary)
    return 0
