#!/usr/bin/env python
"""Evaluate CT-MVSNet: depth maps -> fused point clouds -> metrics, as the official ``test.py``.

Usage::

    python eval.py --preset dtu --data /data/dtu_test --checkpoint model_dtu.ckpt --out outputs/dtu
    python eval.py --preset tnt --data /data/TankandTemples --checkpoint model_bld.ckpt \\
        --out outputs/tnt
    python eval.py --preset synthetic --data /tmp/syn --scans scan1 "model.ndepths=(16,8,8)" \\
        data.num_views=3 fusion.thres_view=2 --out outputs/syn
    python eval.py --demo --out outputs/demo         # a generated scene, end to end

Writes under ``--out``: ``{scan}/depth_est/{vid:08}.pfm``, ``{scan}/confidence/{vid:08}.pfm``,
``{scan}/cams/``, ``{scan}/images/`` and PNG previews (the official layout), ``{scan}/mask/`` and
``{scan}/fusion_summary.json``, the cloud ``mvsnet{NNN}_l3.ply`` (DTU) or ``{scene}.ply``,
``metrics.json`` / ``metrics.md`` where GT exists (DTU SampleSet via ``--dtu-eval-root``, or the
``Points/stl`` GT clouds of the synthetic scenes under the data root), ``depth_metrics.json`` /
``.md`` where GT depth maps exist (``{scan}/depth_gt/{vid:08}.pfm``), and ``eval_summary.json``.

Overrides: ``model.<field>=value`` and ``data.<field>=value`` (``ctmvs_jax.config``), and
``fusion.<field>=value`` (``ctmvs_jax.fusion.FusionConfig``), e.g. ``fusion.conf_threshold=0.1``.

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

# Fusion method per preset: the official scripts' choice (test_dtu.sh: gipuma; test_tnt.sh:
# dynamic_fusion.py); test.py's own --filter_method default (normal) elsewhere.
DEFAULT_FUSION = {"dtu": "gipuma", "tnt": "dynamic"}
FALLBACK_FUSION = "normal"

logger = logging.getLogger("eval")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="eval.py", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="overrides: model.<field>=v, data.<field>=v, fusion.<field>=v")
    p.add_argument("overrides", nargs="*", metavar="section.field=value",
                   help="config overrides (model.*, data.*, fusion.*)")
    p.add_argument("--preset", default="dtu",
                   help="dtu | tnt | synthetic | blendedmvs (default dtu)")
    p.add_argument("--data", type=Path, help="data root (DTU-eval / general scene folder, or T&T)")
    p.add_argument("--scans", nargs="+", help="scan / scene names (default: the data's list)")
    p.add_argument("--scan-list", type=Path, help="file with one scan name per line")
    p.add_argument("--checkpoint", type=Path,
                   help="official .ckpt, state_dict .npz, Flax msgpack or orbax directory")
    p.add_argument("--out", type=Path, help="output folder (default outputs/<preset>)")
    p.add_argument("--fusion", choices=("normal", "dynamic", "gipuma"),
                   help="fusion method (default: dtu gipuma, tnt dynamic, others normal)")
    p.add_argument("--no-fusion", action="store_true", help="stop after the depth maps")
    p.add_argument("--no-metrics", action="store_true", help="skip the point-cloud metrics")
    p.add_argument("--skip-inference", action="store_true",
                   help="reuse depth maps already in --out (fusion / metrics only)")
    p.add_argument("--no-previews", action="store_true", help="no PNG previews")
    p.add_argument("--stage-previews", action="store_true",
                   help="also preview the three stage confidences")
    p.add_argument("--dtu-eval-root", type=Path,
                   help="DTU SampleSet 'MVS Data' folder (ObsMask/, Points/stl/) for the official "
                        "metrics (default: the data root, if it holds Points/stl)")
    p.add_argument("--tnt-tau", type=float,
                   help="T&T F-score threshold (needs {scene}/{scene}.ply)")
    p.add_argument("--batch-per-device", type=int, default=1, help="reference views per device")
    p.add_argument("--seed", type=int, default=0, help="seed of the random weights (no checkpoint)")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bars")
    p.add_argument("--demo", action="store_true",
                   help="generate a synthetic scene into --out and evaluate it with the shipped "
                        "checkpoint and, for comparison, untrained (ctmvs_jax.demo)")
    p.add_argument("--no-compare", action="store_true",
                   help="--demo: skip the untrained comparison run")
    return p


def _reclaim_overrides(args) -> None:
    """``--scans a b model.x=1``: argparse gives the override to ``--scans``; move it back."""
    if args.scans:
        prefixes = ("model.", "data.", "train.", "fusion.")
        claimed = [s for s in args.scans if "=" in s and s.startswith(prefixes)]
        args.scans = [s for s in args.scans if s not in claimed] or None
        args.overrides = list(args.overrides) + claimed


def split_overrides(overrides: list[str]) -> tuple[list[str], list[str]]:
    """``(model./data./train. overrides, fusion. overrides)``."""
    fusion = [o for o in overrides if o.strip().startswith("fusion.")]
    return [o for o in overrides if o not in fusion], fusion


def fusion_config_for(preset: str, dataset: str, method: str | None, overrides: list[str]):
    """The official thresholds of ``method`` for the data set, then ``fusion.<field>=v``."""
    from ctmvs_jax.config import parse_value
    from ctmvs_jax.fusion import FusionConfig

    method = method or DEFAULT_FUSION.get(preset, FALLBACK_FUSION)
    config = FusionConfig.tnt(method) if dataset == "tnt" else FusionConfig.dtu(method)
    names = {f.name for f in dataclasses.fields(FusionConfig)}
    for item in overrides:
        key, sep, text = item.partition("=")
        field = key.strip()[len("fusion."):]
        if not sep or field not in names:
            raise ValueError(f"override {item!r}: expected fusion.<field>=value with a field of "
                             f"FusionConfig ({', '.join(sorted(names))})")
        value = parse_value(text.strip(), getattr(config, field), f"override {key.strip()}")
        config = dataclasses.replace(config, **{field: value})
    return config


def resolve_scans(args, data_config) -> list[str] | None:
    """``--scans``, ``--scan-list``, ``data.test_list``, ``ROOT/test.txt`` (DTU-eval / general:
    the synthetic layouts write it) or ``ROOT/{data.tnt_split}.txt`` (T&T), every scan folder
    with a ``pair.txt`` for ``general``; None = the loader's packaged list."""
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
    if data_config.dataset == "general":
        return sorted(p.name for p in root.iterdir() if (p / "pair.txt").is_file())
    return None


def load_weights(checkpoint: Path | None, model_config, seed: int = 0) -> dict:
    """The checkpoint's variables; without one, random weights and a loud warning."""
    from ctmvs_jax import inference

    if checkpoint is not None:
        return inference.load_variables(checkpoint, model_config)
    banner = ("NO CHECKPOINT GIVEN: running with RANDOM weights (seed %d). Depth maps, fused "
              "clouds and metrics are meaningless; pass --checkpoint for real results." % seed)
    warnings.warn(banner, stacklevel=2)
    print("\n" + "!" * 100 + "\n!!! " + banner + "\n" + "!" * 100 + "\n", file=sys.stderr)
    return inference.random_variables(model_config, seed)


def evaluate(args) -> dict:
    """Everything but argument parsing: config, weights, :func:`run_evaluation`."""
    from ctmvs_jax import inference
    from ctmvs_jax.config import apply_overrides, get_preset

    if args.data is None:
        raise ValueError("--data ROOT is required (or --demo)")
    if not args.data.is_dir():
        raise FileNotFoundError(f"data folder not found: {args.data.resolve()}")
    config_overrides, fusion_overrides = split_overrides(args.overrides)
    config = apply_overrides(get_preset(args.preset), config_overrides)
    config = dataclasses.replace(config, data=dataclasses.replace(config.data, root=str(args.data)))
    fusion_config = fusion_config_for(args.preset, config.data.dataset, args.fusion,
                                      fusion_overrides)
    variables = None
    if not args.skip_inference:
        variables = load_weights(args.checkpoint, config.model, args.seed)
    out = args.out or Path("outputs") / args.preset
    return inference.run_evaluation(
        config, out, variables=variables, fusion_config=fusion_config,
        scans=resolve_scans(args, config.data), run_inference=not args.skip_inference,
        run_fusion=not args.no_fusion, run_metrics=not args.no_metrics,
        previews=not args.no_previews, stage_previews=args.stage_previews,
        dtu_eval_root=args.dtu_eval_root, tnt_tau=args.tnt_tau,
        per_device_batch=args.batch_per_device, progress=not args.no_progress,
        extra_summary={
            "checkpoint": None if args.checkpoint is None else str(args.checkpoint.resolve()),
            "random_weights": args.checkpoint is None and not args.skip_inference,
            "overrides": list(args.overrides)})


def run_demo(out_dir: Path, checkpoint: Path | None = None, overrides: list[str] | None = None,
             progress: bool = True, compare_untrained: bool = True) -> dict:
    """Hook for ``--demo`` (:func:`ctmvs_jax.demo.run_demo`): a generated scene evaluated with
    the shipped checkpoint (or ``checkpoint``), and with the same network untrained."""
    from ctmvs_jax.demo import run_demo as demo

    return demo(out_dir, checkpoint, overrides, compare_untrained=compare_untrained,
                progress=progress)


def _report(summary: dict) -> None:
    for scan, record in summary["per_scan"].items():
        parts = [scan]
        if "inference" in record:
            inf = record["inference"]
            parts.append(f"{inf['num_views']} views in {inf['seconds']['total']:.1f} s")
        if "fusion" in record:
            parts.append(f"{record['fusion']['total_points']} points -> {record['fusion']['ply']}")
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
    args = build_parser().parse_intermixed_args(argv)
    _reclaim_overrides(args)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    for name in ("ctmvs_jax", "eval"):
        logging.getLogger(name).setLevel(logging.INFO)
    try:
        if args.demo:
            summary = run_demo(args.out or Path("outputs/demo"), args.checkpoint, args.overrides,
                               progress=not args.no_progress,
                               compare_untrained=not args.no_compare)
        else:
            summary = evaluate(args)
    except (FileNotFoundError, ImportError, ValueError) as err:
        print(f"eval.py: error: {err}", file=sys.stderr)
        return 2
    _report(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
