"""The named presets, the one place that names settings: :func:`get_preset` (``dtu``,
``blendedmvs``, ``synthetic``, ``tnt``), :func:`fusion_preset` (the official fusion thresholds
per method and data set) and :func:`evaluation_config` (a config as evaluation reads it)."""

from __future__ import annotations

import dataclasses

from .schema import (METHODS, Config, ConfigError, CTMVSNetConfig, DataConfig, EvalConfig,
                     FusionConfig, LossConfig, OptimConfig, TrainConfig)


#: Presets of :func:`get_preset`; ``train.py`` trains the first three, ``eval.py`` evaluates
#: :data:`EVAL_PRESETS`.
PRESETS = ("dtu", "blendedmvs", "synthetic", "tnt")
TRAIN_PRESETS = ("dtu", "blendedmvs", "synthetic")
EVAL_PRESETS = ("dtu", "tnt", "synthetic")


def fusion_preset(method: str = "normal", dataset: str = "dtu") -> FusionConfig:
    """CT-MVSNet's official thresholds of fusion ``method`` for a data set (``"tnt"`` or any
    other: DTU's). Sources:

    - normal, DTU: ``conf_threshold=0.03``, ``thres_view=5`` are the ``--conf`` /
      ``--thres_view`` defaults of CT-MVSNet ``test.py`` (TransMVSNet's are 0.3 / 5); 1 px and
      0.01 are hard-coded in ``check_geometric_consistency``; all sources of ``pair.txt`` are
      used (the ``src_views[:num_view]`` cut is commented out there), i.e. the 10 DTU sources.
    - dynamic, T&T: ``--photo_threshold=0.18 --thres_view=5`` from CT-MVSNet
      ``scripts/test_tnt.sh``; levels ``range(2, 11)``, ``i/4`` px, ``i/1300`` from
      ``dynamic_fusion.py``. Its DTU branch hard-codes a photo threshold of 0.3 and uses the
      argparse default ``thres_view=3``.
    - gipuma, DTU: ``--prob_threshold 0.01 --disp_threshold 0.25 --num_consistent 3`` are the
      CT-MVSNet ``test.py`` defaults used by ``scripts/test_dtu.sh`` (TransMVSNet: 0.05 / 0.25 /
      5); ``normal_thresh=360`` degrees (never rejects; the normals fed to fusibile are fake
      constants anyway) and all views of the scene (fusibile's default) from ``gipuma.py``.
    - normal / gipuma have no official T&T setting and use DTU's.
    """
    if method == "dynamic" and dataset == "tnt":
        return FusionConfig(method="dynamic", conf_threshold=0.18, thres_view=5)
    if method == "normal":
        return FusionConfig(method="normal", conf_threshold=0.03, thres_view=5)
    if method == "dynamic":
        return FusionConfig(method="dynamic", conf_threshold=0.3, thres_view=3)
    if method == "gipuma":
        return FusionConfig(method="gipuma", conf_threshold=0.01, disp_threshold=0.25,
                            num_consistent=3)
    raise ConfigError(f"fusion.method={method!r}: expected one of {METHODS}")


def default_fusion(method: str) -> FusionConfig:
    """Each method's usual setting: DTU's for normal / gipuma, T&T's for dynamic (its use)."""
    return fusion_preset(method, "tnt" if method == "dynamic" else "dtu")


def get_preset(name: str) -> Config:
    """Named presets carrying the paper's values; the fusion method per preset is the official
    scripts' choice (``test_dtu.sh``: gipuma; ``test_tnt.sh``: ``dynamic_fusion.py``;
    ``test.py``'s own ``--filter_method`` default, normal, elsewhere).

    - ``dtu``: train N=5 at 512x640, 192 planes, interval x1.06; eval N=5 at most 864x1152,
      gipuma fusion. The loss is CE only (``loss.fm_weight=0``), not the paper's CE + 1.2 FM:
      on the ``synthetic`` stream (``docs/training.md``, "The loss, measured") CE only ended
      1,000 iterations at 65.5 mm / 5.1 % within 4 mm, CE + FM at 65.9 / 4.0 (the paper's
      form; its loss goes negative) and 66.1 / 3.8 (the official form), and the official form
      fine-tuning the shipped weights lost 2.7 points within 4 mm in 400 iterations. The
      paper's loss: ``--set loss.fm_weight=1.2`` (its form and clamp are the defaults).
    - ``blendedmvs``: fine-tune N=4 at 576x768, lr 2e-4, x0.5 after epochs 6, 10, 14.
    - ``tnt``: N=10, interval x1.0, full resolution (long side 1920), dynamic fusion.
    - ``synthetic``: a CPU-sized recipe on fresh rendered scenes (:mod:`ctmvs_jax.data.stream`),
      normal fusion.
    """
    model = CTMVSNetConfig()
    if name == "dtu":
        return Config(name, model, DataConfig(), loss=LossConfig(fm_weight=0.0),
                      fusion=fusion_preset("gipuma", "dtu"))
    if name == "blendedmvs":
        return Config(
            name, model,
            DataConfig(dataset="blendedmvs", num_views=4, height=576, width=768, interval_scale=1.0),
            OptimConfig(lr=2e-4, lr_milestones=(6, 10, 14)), fusion=fusion_preset("normal"))
    if name == "tnt":
        return Config(
            name, model,
            # As the official tnt_eval.py: cams_1 (hard-coded there) and each scene at its own
            # size floored to 32: 1920x1080 -> 1920x1056, the 2048x1080 scenes (Lighthouse,
            # M60, Panther) -> 2048x1056, hence the 1088x2048 bound.
            DataConfig(dataset="tnt", num_views=10, interval_scale=1.0, max_h=1088, max_w=2048,
                       light_idx=-1, tnt_cams="cams_1"),
            fusion=fusion_preset("dynamic", "tnt"))
    if name == "synthetic":
        # A CPU-sized recipe on fresh rendered scenes (ctmvs_jax.data.stream): N=3 at 64x96
        # (the network is fully convolutional; the stream's focal lengths give the pixel scale
        # of 128x160 to 320x400 images), 250 samples per epoch (new seeds every epoch),
        # validation on 32 held-out scenes every epoch. Evaluated at N=5 as DTU (docs/training.md,
        # "Evaluated with 5 views per depth map": fused clouds of 6 held-out scenes 2.17x ->
        # 1.99x the GT fusion).
        return Config(
            name, model,
            DataConfig(dataset="synthetic", num_views=3, height=64, width=96, max_h=128,
                       max_w=160, num_workers=2, prefetch=4, stream_length=250,
                       stream_val_length=32),
            OptimConfig(warmup_iters=200, lr_milestones=(24, 32)),
            LossConfig(fm_weight=0.0),
            TrainConfig(epochs=40, log_every=25, image_every=250, checkpoint_every=250,
                        validate_at_start=True, output_dir="runs/synthetic"),
            fusion=fusion_preset("normal"), eval=EvalConfig(num_views=5))
    raise ConfigError(f"unknown preset {name!r}: expected one of {', '.join(PRESETS)}")


def evaluation_config(config: Config) -> Config:
    """``config`` as evaluation reads it: ``data.num_views`` is ``eval.num_views`` where that is
    set; the on-the-fly ``synthetic`` data set has no test split, and its scenes on disk
    (``eval.py --demo``, ``train.py --generate-synthetic``) are in the DTU-eval layout, so
    evaluation reads them as ``dtu``."""
    data = config.data
    if config.eval.num_views is not None:
        data = dataclasses.replace(data, num_views=config.eval.num_views)
    if data.dataset == "synthetic":
        data = dataclasses.replace(data, dataset="dtu")
    return dataclasses.replace(config, data=data)
