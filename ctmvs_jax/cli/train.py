"""``train.py`` / ``ctmvs-train``: train CT-MVSNet (the paper's recipe; :mod:`ctmvs_jax.training`).

Examples::

    # CPU demo on rendered scenes (generated on the fly, no files):
    python train.py --preset synthetic --workdir runs/synthetic

    # DTU (N=5, 512x640, 192 planes x1.06, 16 epochs), then resume after an interruption:
    python train.py --preset dtu --data /data/dtu_training --workdir runs/dtu
    python train.py --preset dtu --data /data/dtu_training --workdir runs/dtu --resume

    # BlendedMVS fine-tuning from the DTU checkpoint (N=4, 576x768, lr 2e-4):
    python train.py --preset blendedmvs --data /data/BlendedMVS --workdir runs/bld \\
        --init-from runs/dtu/checkpoints

    # Any config field: --set section.field=value (repeatable; the fields are listed below)
    python train.py --preset dtu --data ... --set optim.lr=5e-4 model.dtype=bfloat16 \\
        model.remat_cost_regularizer=true   # (train.lr=..., the older spelling, works too)

A resumed run must have the stored run's settings: a difference (other than the loop's
bookkeeping: length, logging, checkpoint cadence, data location and loader threads) is refused,
naming the fields, unless ``--allow-config-change``. SIGTERM (preemption) or Ctrl-C saves a
checkpoint at the current step and exits with ``128 + signal number`` after one line saying how
to resume. TensorBoard: ``tensorboard --logdir WORKDIR``. Multi-host runs call
``jax.distributed.initialize()`` when the usual environment (``JAX_COORDINATOR_ADDRESS``, SLURM,
Open MPI) is present.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

from ctmvs_jax.cli.common import (add_cache_arguments, add_set_argument, apply_cache_arguments,
                                  config_epilog, peek_preset, report_error)
from ctmvs_jax.config import TRAIN_PRESETS, Config, get_preset
from ctmvs_jax.overrides import apply_overrides

PROG = "train.py"
DEFAULT_PRESET = "synthetic"
# The generated DTU-layout demo data set (--generate-synthetic): scenes (the last one is the
# validation scan) and views per scene; seeds SYNTHETIC_SEED + 1 ... are disjoint from the demo
# scene's (ctmvs_jax.demo.DEMO_SEED).
SYNTHETIC_SCENES = 5
SYNTHETIC_VIEWS = 8
SYNTHETIC_SEED = 100

logger = logging.getLogger("train")

__all__ = ["build_parser", "build_config", "generate_synthetic", "main"]


def build_parser(preset: str = DEFAULT_PRESET) -> argparse.ArgumentParser:
    """The parser; ``--help`` lists every config field with ``preset``'s values."""
    examples = __doc__.split("\n\n", 1)[1]
    parser = argparse.ArgumentParser(
        prog=PROG, description="Train CT-MVSNet (the paper's recipe).",
        epilog=config_epilog(preset, ("model", "data", "optim", "loss", "train"), examples),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=TRAIN_PRESETS, default=DEFAULT_PRESET)
    parser.add_argument("--data", type=Path, help="data set root (sets data.root)")
    parser.add_argument("--workdir", type=Path,
                        help="run folder for checkpoints and TensorBoard (default train.output_dir)")
    parser.add_argument("--resume", action="store_true",
                        help="continue from the latest readable checkpoint in WORKDIR")
    parser.add_argument("--allow-config-change", action="store_true",
                        help="--resume although the settings differ from the stored run's")
    parser.add_argument("--init-from", type=Path,
                        help="start from these weights with a fresh optimiser (our checkpoint "
                             "folder, an official .ckpt or a state_dict .npz)")
    add_set_argument(parser)
    parser.add_argument("--generate-synthetic", action="store_true",
                        help="write a synthetic DTU-layout data set to --data first if it is missing")
    parser.add_argument("--synthetic-scenes", type=int, default=SYNTHETIC_SCENES)
    parser.add_argument("--synthetic-views", type=int, default=SYNTHETIC_VIEWS)
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    parser.add_argument("--print-config", action="store_true", help="print the config and exit")
    add_cache_arguments(parser)
    return parser


def generate_synthetic(root: Path, config: Config, scenes: int, views: int) -> None:
    """Render ``scenes`` synthetic scans at the config's image size in the DTU training layout."""
    from ctmvs_jax.data import layouts, synthetic

    logger.info("generating %d synthetic scenes (%d views, %dx%d) under %s", scenes, views,
                config.data.height, config.data.width, root)
    rendered = synthetic.generate_scenes(scenes, seed=SYNTHETIC_SEED, height=config.data.height,
                                         width=config.data.width, num_views=views)
    layouts.write_dtu_train_layout(root, rendered)


def build_config(args: argparse.Namespace) -> Config:
    """The preset, ``--data`` / ``--init-from``, then the ``--set`` overrides (in order)."""
    overrides = list(args.overrides)
    if args.data is not None:
        overrides.insert(0, f"data.root={args.data}")
    if args.init_from is not None:
        overrides.append(f"train.init_from={args.init_from}")
    config = apply_overrides(get_preset(args.preset), overrides)
    if config.data.dataset == "synthetic" and args.data is not None:
        # --data names files: the synthetic preset then reads (or --generate-synthetic writes)
        # a DTU-training-layout set there instead of rendering scenes on the fly.
        config = dataclasses.replace(config, data=dataclasses.replace(config.data, dataset="dtu"))
    root = Path(config.data.root)
    if config.data.dataset == "dtu":
        # a generated (or custom) DTU-layout set carries its own scan lists; a list given with
        # --set is kept (each list separately: --set data.val_list=... alone was overwritten)
        lists = {field: str(root / name) for field, name in
                 (("train_list", "train.txt"), ("val_list", "val.txt"))
                 if getattr(config.data, field) is None and (root / name).is_file()}
        config = dataclasses.replace(config, data=dataclasses.replace(config.data, **lists))
    return config


def _check_data(args, config: Config) -> Config:
    """The data folder exists (or is generated); raises ``ValueError`` with the advice."""
    if config.data.dataset == "synthetic":  # rendered on the fly: no files
        return config
    if not config.data.root:
        raise ValueError("no data set: pass --data PATH (or --set data.root=PATH)")
    root = Path(config.data.root)
    if not root.is_dir():
        if not args.generate_synthetic:
            raise ValueError(f"the data folder {root.resolve()} does not exist. Point --data at a "
                             f"data set in the {config.data.dataset!r} layout, or add "
                             f"--generate-synthetic to write a synthetic one there")
        generate_synthetic(root, config, args.synthetic_scenes, args.synthetic_views)
        config = build_config(args)
    return config


def main(argv: list[str] | None = None) -> int:
    """Parse, check, train; ``0`` when done, ``2`` on a user error, ``128 + signal`` when
    stopped by SIGTERM / SIGINT (after saving a checkpoint)."""
    args = build_parser(peek_preset(argv, DEFAULT_PRESET, TRAIN_PRESETS)).parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    for noisy in ("absl", "jax._src.xla_bridge"):  # orbax's per-save INFO lines, backend probing
        logging.getLogger(noisy).setLevel(logging.WARNING)
    try:
        config = build_config(args)
        if args.print_config:
            print(json.dumps(dataclasses.asdict(config), indent=1))
            return 0
        config = _check_data(args, config)
    except ValueError as err:
        return report_error(PROG, err)
    if args.preset == "blendedmvs" and not config.train.init_from:
        logger.warning("the blendedmvs preset fine-tunes a DTU checkpoint: pass --init-from")

    apply_cache_arguments(args)
    import jax

    from ctmvs_jax import training
    from ctmvs_jax.data import MVSFormatError
    from ctmvs_jax.weights import WeightsError, WeightsMismatchError

    training.maybe_initialize_distributed()
    workdir = args.workdir or Path(config.train.output_dir)
    logger.info("preset %s: %d process(es), %d device(s); run folder %s", args.preset,
                jax.process_count(), jax.device_count(), workdir)
    user_errors = (FileNotFoundError, ValueError, WeightsError, WeightsMismatchError,
                   MVSFormatError, training.RunError)
    try:
        training.check_workdir(workdir)  # before anything compiles
        setup = training.setup_training(config)
    except user_errors as err:
        return report_error(PROG, err)
    try:
        result = training.train_and_evaluate(
            config, workdir, resume=args.resume, progress=not args.no_progress,
            allow_config_change=args.allow_config_change, setup=setup)
    except (WeightsMismatchError, training.RunError, MVSFormatError, FileNotFoundError) as err:
        return report_error(PROG, err)  # (an input changed after the set-up's check of them)
    if result["interrupted"] is not None:
        print(f"{PROG}: stopped by {result['interrupted'].name} at iteration "
              f"{result['iteration']}; checkpoint saved in {workdir / 'checkpoints'}; continue "
              f"with --resume", file=sys.stderr)
        return 128 + int(result["interrupted"])
    summary = {"iteration": result["iteration"], "skipped_steps": result["skipped_steps"],
               "val": result["val"], "workdir": str(workdir)}
    print(json.dumps(summary))
    return 0
