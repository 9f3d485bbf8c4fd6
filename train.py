#!/usr/bin/env python
"""Train CT-MVSNet (the paper's recipe; see ``ctmvs_jax.train``).

Examples::

    # CPU demo on a generated data set (minutes):
    python train.py --preset synthetic --data runs/synthetic_data --generate-synthetic

    # DTU (N=5, 512x640, 192 planes x1.06, 16 epochs), then resume after an interruption:
    python train.py --preset dtu --data /data/dtu_training --workdir runs/dtu
    python train.py --preset dtu --data /data/dtu_training --workdir runs/dtu --resume

    # BlendedMVS fine-tuning from the DTU checkpoint (N=4, 576x768, lr 2e-4):
    python train.py --preset blendedmvs --data /data/BlendedMVS --workdir runs/bld \\
        --init-from runs/dtu/checkpoints

    # Any config field: --set section.field=value (repeatable)
    python train.py --preset dtu --data ... --set train.lr=5e-4 model.dtype=bfloat16 \\
        model.remat_cost_regularizer=true

TensorBoard: ``tensorboard --logdir WORKDIR``. Multi-host runs call ``jax.distributed.initialize()``
when the usual environment (``JAX_COORDINATOR_ADDRESS``, SLURM, Open MPI) is present.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

from ctmvs_jax.config import Config, apply_overrides, get_preset

PRESETS = ("dtu", "blendedmvs", "synthetic")
# The generated demo data set: scenes (the last one is the validation scan) and views per scene.
SYNTHETIC_SCENES = 5
SYNTHETIC_VIEWS = 8
# Scenes get seeds SYNTHETIC_SEED + 1 ...: disjoint from eval.py's demo scene (seed 1).
SYNTHETIC_SEED = 100

logger = logging.getLogger("train")


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     epilog=__doc__.split("\n\n", 1)[1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=PRESETS, default="synthetic")
    parser.add_argument("--data", type=Path, help="data set root (sets data.root)")
    parser.add_argument("--workdir", type=Path,
                        help="run folder for checkpoints and TensorBoard (default train.output_dir)")
    parser.add_argument("--resume", action="store_true",
                        help="continue from the latest readable checkpoint in WORKDIR")
    parser.add_argument("--init-from", type=Path,
                        help="start from these weights with a fresh optimiser (our checkpoint "
                             "folder, an official .ckpt or a state_dict .npz)")
    parser.add_argument("--set", dest="overrides", nargs="+", action="extend", default=[],
                        metavar="SECTION.FIELD=VALUE", help="override config fields")
    parser.add_argument("--generate-synthetic", action="store_true",
                        help="write a synthetic DTU-layout data set to --data first if it is missing")
    parser.add_argument("--synthetic-scenes", type=int, default=SYNTHETIC_SCENES)
    parser.add_argument("--synthetic-views", type=int, default=SYNTHETIC_VIEWS)
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    parser.add_argument("--print-config", action="store_true", help="print the config and exit")
    return parser.parse_args(argv)


def generate_synthetic(root: Path, config: Config, scenes: int, views: int) -> None:
    """Render ``scenes`` synthetic scans at the config's image size in the DTU training layout."""
    from ctmvs_jax.data import layouts, synthetic

    logger.info("generating %d synthetic scenes (%d views, %dx%d) under %s", scenes, views,
                config.data.height, config.data.width, root)
    rendered = synthetic.generate_scenes(scenes, seed=SYNTHETIC_SEED, height=config.data.height,
                                         width=config.data.width, num_views=views)
    layouts.write_dtu_train_layout(root, rendered)


def build_config(args: argparse.Namespace) -> Config:
    config = get_preset(args.preset)
    overrides = list(args.overrides)
    if args.data is not None:
        overrides.insert(0, f"data.root={args.data}")
    if args.init_from is not None:
        overrides.append(f"train.init_from={args.init_from}")
    config = apply_overrides(config, overrides)
    root = Path(config.data.root)
    if config.data.dataset == "dtu" and config.data.train_list is None and (root / "train.txt").is_file():
        # a generated (or custom) DTU-layout set carries its own scan lists
        config = dataclasses.replace(config, data=dataclasses.replace(
            config.data, train_list=str(root / "train.txt"), val_list=str(root / "val.txt")))
    return config


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    for noisy in ("absl", "jax._src.xla_bridge"):  # orbax's per-save INFO lines, backend probing
        logging.getLogger(noisy).setLevel(logging.WARNING)
    try:
        config = build_config(args)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.print_config:
        print(json.dumps(dataclasses.asdict(config), indent=1))
        return 0
    if not config.data.root:
        print("error: no data set: pass --data PATH (or --set data.root=PATH)", file=sys.stderr)
        return 2
    root = Path(config.data.root)
    if not root.is_dir():
        if not args.generate_synthetic:
            print(f"error: the data folder {root.resolve()} does not exist. Point --data at a data "
                  f"set in the {config.data.dataset!r} layout, or add --generate-synthetic to write "
                  f"a synthetic one there", file=sys.stderr)
            return 2
        generate_synthetic(root, config, args.synthetic_scenes, args.synthetic_views)
        config = build_config(args)
    if args.preset == "blendedmvs" and not config.train.init_from:
        logger.warning("the blendedmvs preset fine-tunes a DTU checkpoint: pass --init-from")

    import jax

    from ctmvs_jax.data import MVSFormatError
    from ctmvs_jax.train import (BatchSizeError, CheckpointMismatchError,
                                 maybe_initialize_distributed, train_and_evaluate)

    maybe_initialize_distributed()
    workdir = args.workdir or Path(config.train.output_dir)
    logger.info("preset %s on %s: %d process(es), %d device(s); run folder %s", args.preset, root,
                jax.process_count(), jax.device_count(), workdir)
    try:
        result = train_and_evaluate(config, workdir, resume=args.resume,
                                    progress=not args.no_progress)
    except (FileNotFoundError, CheckpointMismatchError, BatchSizeError, MVSFormatError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    summary = {"iteration": result["iteration"], "skipped_steps": result["skipped_steps"],
               "val": result["val"], "workdir": str(workdir)}
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
