"""The one typed config tree: model, data, optimiser, loss, training loop, fusion and evaluation
settings (the presets that fill it: :mod:`ctmvs_jax.config.presets`).

Every number the network needs comes from :class:`CTMVSNetConfig`; the defaults are the official
CT-MVSNet values (``../shared/REFERENCE.md``). :class:`Config` holds one section per idea:
``model`` (:class:`CTMVSNetConfig`), ``data`` (:class:`DataConfig`), ``optim``
(:class:`OptimConfig`), ``loss`` (:class:`LossConfig`), ``train`` (:class:`TrainConfig`, the
loop), ``fusion`` (:class:`FusionConfig`) and ``eval`` (:class:`EvalConfig`). ``optim`` and
``loss`` are all that shape the compiled train step besides ``model``. Each section
checks its values when built (:class:`ConfigError`, one line naming ``section.field``).

Presets live in :mod:`ctmvs_jax.config.presets` and only there: ``get_preset`` and
``fusion_preset`` (the official fusion thresholds). Overrides ``section.field=value``, typed from these annotations:
:mod:`ctmvs_jax.overrides`. Configs stored before ``optim`` / ``loss`` had their own sections
are read through :func:`upgrade_config_dict`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping

from ctmvs_jax.op_forms import resolve_ops


AttentionKind = Literal["self", "cross"]
# Parts that CTMVSNetConfig.keep_float32 can keep in float32 under a lower-precision dtype.
FLOAT32_PARTS = ("features", "amt", "cost_volume", "regularizer", "prob_logits")


@dataclass(frozen=True)
class CTMVSNetConfig:
    """Architecture of the three-stage CT-MVSNet cascade.

    Attributes:
      ndepths: depth hypotheses per stage (coarse to fine).
      depth_interval_ratios: hypothesis spacing per stage in units of the base interval
        ``(dv[-1] - dv[0]) / num_depth``.
      feature_base_channels: FeatureNet base width; stage features have 4x, 2x, 1x this.
      cost_base_channels: base width of each stage's 3D U-Net.
      attention_heads: heads of every linear attention layer.
      attention_embed_dim: token width inside AMT (the official 32).
      amt_layers: per stage, the order of intra ("self") and inter ("cross") attention layers.
      amt_patch_sizes: per stage, the patch-embedding stride (the paper's adaptive sampling).
      amt_ffn_ratio: hidden width of the encoder MLP as a multiple of the token width.
      layer_norm_eps: LayerNorm epsilon (PyTorch's 1e-5).
      bn_momentum: Flax BatchNorm decay (PyTorch momentum 0.1).
      bn_eps: BatchNorm epsilon.
      dtype: compute dtype ("float32" or "bfloat16"); parameters stay float32.
      remat_cost_regularizer: wrap the 3D U-Nets in ``jax.checkpoint`` to save memory (on
        XLA:CPU little: 13.6 -> 13.3 GB, 4 % slower, N=5 at 512x640).
      remat_feature_heads: recompute FeatureNet's deformable heads (DCN offsets, bilinear tables,
        BatchNorm activations) in the backward pass instead of keeping them: they are the
        largest full-resolution activations of the training step.
      remat_view_costs: recompute each source view's warped features and weighted squared
        difference in the backward pass, so training memory does not grow with the number of
        views (the fold's carry is the only per-stage volume kept).
      ops: implementation per op family (:mod:`ctmvs_jax.op_forms`): "auto" (CPU-tuned forms on
        CPU, plain XLA ops elsewhere but the row-gather DCN on GPUs), "cpu_tuned" or "xla", with per-family overrides, e.g.
        "xla,dcn=cpu_tuned". Same values and gradients either way, up to summation order.
      keep_float32: parts computed in float32 when ``dtype`` is lower precision (any of
        ``FLOAT32_PARTS``; the softmax and the geometry are always float32). Default none: no
        part helped (``docs/performance.md``, "bfloat16"; ``benchmarks/bench_precision.py``).
      (The remat options change memory and time of training only; values and gradients are the
      same, and inference ignores them.)
    """

    ndepths: tuple[int, ...] = (48, 32, 8)
    depth_interval_ratios: tuple[float, ...] = (4.0, 1.0, 0.5)
    feature_base_channels: int = 8
    cost_base_channels: tuple[int, ...] = (8, 8, 8)
    attention_heads: int = 8
    attention_embed_dim: int = 32
    amt_layers: tuple[tuple[AttentionKind, ...], ...] = (
        ("self", "cross", "cross"),
        ("self", "cross"),
        ("self", "self", "cross"),
    )
    amt_patch_sizes: tuple[int, ...] = (1, 2, 4)
    amt_ffn_ratio: int = 2
    layer_norm_eps: float = 1e-5
    bn_momentum: float = 0.9
    bn_eps: float = 1e-5
    dtype: str = "float32"
    remat_cost_regularizer: bool = False
    remat_feature_heads: bool = True
    remat_view_costs: bool = True
    ops: str = "auto"
    keep_float32: tuple[str, ...] = ()

    def __post_init__(self):
        n = len(self.ndepths)
        if n != 3:
            raise ValueError(f"CTMVSNetConfig.ndepths: expected 3 stages, got {self.ndepths}")
        for name in ("depth_interval_ratios", "cost_base_channels", "amt_layers", "amt_patch_sizes"):
            if len(getattr(self, name)) != n:
                raise ValueError(
                    f"CTMVSNetConfig.{name}: expected {n} entries (one per stage), got "
                    f"{getattr(self, name)!r}")
        for stage, depth in enumerate(self.ndepths):
            if depth < 8 or depth % 8:
                raise ValueError(
                    f"CTMVSNetConfig.ndepths[{stage}]={depth}: the 3D U-Net halves the depth axis "
                    f"three times, so every stage needs a positive multiple of 8 hypotheses")
        for stage, layers in enumerate(self.amt_layers):
            if not layers or layers[0] != "self" or any(k not in ("self", "cross") for k in layers):
                raise ValueError(
                    f"CTMVSNetConfig.amt_layers[{stage}]: expected 'self'/'cross' entries starting "
                    f"with 'self' (cross layers attend to the first self layer's reference "
                    f"output), got {layers!r}")
        if self.attention_embed_dim % self.attention_heads:
            raise ValueError(
                f"CTMVSNetConfig.attention_embed_dim={self.attention_embed_dim} is not divisible by "
                f"attention_heads={self.attention_heads}")
        if self.dtype not in ("float32", "bfloat16", "float16"):
            raise ValueError(f"CTMVSNetConfig.dtype: expected float32/bfloat16/float16, got {self.dtype!r}")
        resolve_ops(self.ops, backend="cpu")  # validates the spec (raises naming the field)
        unknown = set(self.keep_float32) - set(FLOAT32_PARTS)
        if unknown:
            raise ValueError(f"CTMVSNetConfig.keep_float32: unknown parts {sorted(unknown)}; "
                             f"expected a subset of {FLOAT32_PARTS}")

    @property
    def feature_channels(self) -> tuple[int, int, int]:
        """Channels of the FeatureNet output per stage: ``(4c, 2c, c)``."""
        c = self.feature_base_channels
        return (4 * c, 2 * c, c)

    @property
    def num_stages(self) -> int:
        return len(self.ndepths)


class ConfigError(ValueError):
    """A config value outside its valid range; the message names ``section.field`` and the
    expectation on one line."""


def _require(ok: bool, where: str, value: Any, expected: str) -> None:
    if not ok:
        raise ConfigError(f"{where}={value!r}: expected {expected}")


#: ``DataConfig.dataset`` values (the loaders of :func:`ctmvs_jax.data.build_dataset`).
DATASETS = ("dtu", "dtu_eval", "blendedmvs", "tnt", "general", "synthetic")


@dataclass(frozen=True)
class DataConfig:
    """Where the data is and how samples are formed.

    Attributes:
      dataset: the loader: "dtu", "dtu_eval", "blendedmvs", "tnt", "general" or "synthetic"
        (fresh rendered scenes, :class:`ctmvs_jax.data.stream.SyntheticStream`; no root needed).
      root: data set root folder.
      train_list: training scan list file (None = the packaged list).
      val_list: validation scan list file (None = the packaged list).
      test_list: evaluation scan list file (None = the packaged list).
      num_views: views per sample (reference + sources), at least 2.
      num_depth: depth planes of the full range (``depth_values`` length).
      interval_scale: multiplies the cam.txt depth interval (positive).
      height: training crop height (a multiple of 32).
      width: training crop width (a multiple of 32).
      max_h: evaluation resize bound, height (sides made multiples of 32).
      max_w: evaluation resize bound, width.
      light_idx: DTU evaluation lighting (-1 = all 7, 3 = the test default).
      train_light_idx: lighting conditions of the DTU training loader: -1 = all 7 (official),
        k = only condition k.
      tnt_split: Tanks and Temples split, "intermediate" or "advanced".
      tnt_cams: Tanks and Temples camera folder, "cams" or "cams_1".
      num_workers: loader threads.
      prefetch: batches loaded ahead.
      stream_length: samples per epoch of the on-the-fly synthetic data (``dataset="synthetic"``,
        a fresh scene per sample).
      stream_val_length: samples of the synthetic data's held-out validation split.
      stream_seed: shifts the synthetic training scenes (not validation's) so that a run started
        from another run's weights sees scenes that run never saw; in [0, 100).
    """

    dataset: str = "dtu"
    root: str = ""
    train_list: str | None = None
    val_list: str | None = None
    test_list: str | None = None
    num_views: int = 5
    num_depth: int = 192
    interval_scale: float = 1.06
    height: int = 512
    width: int = 640
    max_h: int = 864
    max_w: int = 1152
    light_idx: int = 3
    train_light_idx: int = -1
    tnt_split: str = "intermediate"
    tnt_cams: str = "cams"
    num_workers: int = 4
    prefetch: int = 4
    stream_length: int = 100_000
    stream_val_length: int = 48
    stream_seed: int = 0

    def __post_init__(self):
        _require(self.dataset in DATASETS, "data.dataset", self.dataset, f"one of {DATASETS}")
        _require(self.num_views >= 2, "data.num_views", self.num_views,
                 "at least 2 (a reference and a source view)")
        _require(self.num_depth >= 2, "data.num_depth", self.num_depth, "at least 2 depth planes")
        _require(math.isfinite(self.interval_scale) and self.interval_scale > 0,
                 "data.interval_scale", self.interval_scale, "a positive number")
        for name in ("height", "width"):
            value = getattr(self, name)
            _require(value >= 32 and value % 32 == 0, f"data.{name}", value,
                     "a positive multiple of 32 (the 3D U-Net halves the image three times at "
                     "the coarsest stage)")
        _require(self.tnt_split in ("intermediate", "advanced"), "data.tnt_split", self.tnt_split,
                 "'intermediate' or 'advanced'")
        _require(self.tnt_cams in ("cams", "cams_1"), "data.tnt_cams", self.tnt_cams,
                 "'cams' or 'cams_1'")
        for name, least in (("max_h", 32), ("max_w", 32), ("num_workers", 0), ("prefetch", 1),
                            ("stream_length", 1), ("stream_val_length", 1), ("stream_seed", 0)):
            _require(getattr(self, name) >= least, f"data.{name}", getattr(self, name), f">= {least}")


@dataclass(frozen=True)
class OptimConfig:
    """The optimiser and its schedule (the paper's / official ``train.sh`` values). With
    :class:`LossConfig` it is all that shapes the compiled train step besides the model.

    Attributes:
      lr: base learning rate (positive).
      lr_milestones: epochs from whose first iteration the rate is multiplied by ``lr_gamma``
        (official ``--lrepochs 6,8,12:2``).
      lr_gamma: the factor at each milestone.
      warmup_iters: iterations of linear warm-up (official ``WarmupMultiStepLR``; 0 = none).
      warmup_factor: the warm-up starts at ``lr * warmup_factor``.
      weight_decay: coupled L2 decay (``torch.optim.Adam(weight_decay=...)``, not AdamW).
      adam_b1: Adam's first-moment decay.
      adam_b2: Adam's second-moment decay.
    """

    lr: float = 1e-3
    lr_milestones: tuple[int, ...] = (6, 8, 12)
    lr_gamma: float = 0.5
    warmup_iters: int = 500
    warmup_factor: float = 1.0 / 3.0
    weight_decay: float = 1e-4
    adam_b1: float = 0.9
    adam_b2: float = 0.999

    def __post_init__(self):
        _require(math.isfinite(self.lr) and self.lr > 0, "optim.lr", self.lr, "a positive rate")
        _require(all(m >= 0 for m in self.lr_milestones), "optim.lr_milestones",
                 self.lr_milestones, "epochs >= 0")
        _require(self.lr_gamma > 0, "optim.lr_gamma", self.lr_gamma, "a positive factor")
        _require(self.warmup_iters >= 0, "optim.warmup_iters", self.warmup_iters, ">= 0")
        _require(0 < self.warmup_factor <= 1, "optim.warmup_factor", self.warmup_factor,
                 "a factor in (0, 1]")
        _require(self.weight_decay >= 0, "optim.weight_decay", self.weight_decay, ">= 0")
        for name in ("adam_b1", "adam_b2"):
            _require(0 <= getattr(self, name) < 1, f"optim.{name}", getattr(self, name),
                     "a decay in [0, 1)")


#: ``LossConfig.fm_form`` values (:func:`ctmvs_jax.losses.feature_metric_loss`).
FM_FORMS = ("paper", "official", "hybrid")


@dataclass(frozen=True)
class LossConfig:
    """The training loss ``sum_s stage_weights[s] * (ce_weight * CE_s + fm_weight * FM_s)``.

    Attributes:
      ce_weight: the paper's lambda_1 = 2 (cross-entropy).
      fm_weight: the paper's lambda_2 = 1.2 (feature-metric loss; 0 disables it).
      fm_clamp: ``(upsilon_1, upsilon_2)``: the paper's (0.6, 1.7); the official code uses
        (1.2, 3.5).
      fm_eps: the FM ratio's epsilon.
      fm_form: "paper" (``Upsilon * |D - D_gt|``, masked), "official" (``smooth_l1(Upsilon * D -
        Upsilon * D_gt)`` over all pixels) or "hybrid" (paper weight, smooth-L1 error); see
        :func:`ctmvs_jax.losses.feature_metric_loss`.
      stage_weights: per-stage weights (official ``dlossw`` 1, 1, 1).
    """

    ce_weight: float = 2.0
    fm_weight: float = 1.2
    fm_clamp: tuple[float, float] = (0.6, 1.7)
    fm_eps: float = 1e-8
    fm_form: str = "paper"
    stage_weights: tuple[float, ...] = (1.0, 1.0, 1.0)

    def __post_init__(self):
        for name in ("ce_weight", "fm_weight"):
            _require(getattr(self, name) >= 0, f"loss.{name}", getattr(self, name), ">= 0")
        _require(self.fm_clamp[0] < self.fm_clamp[1], "loss.fm_clamp", self.fm_clamp,
                 "(lower, upper) with lower < upper")
        _require(self.fm_eps > 0, "loss.fm_eps", self.fm_eps, "a positive epsilon")
        _require(self.fm_form in FM_FORMS, "loss.fm_form", self.fm_form, f"one of {FM_FORMS}")
        _require(len(self.stage_weights) == 3 and all(w >= 0 for w in self.stage_weights),
                 "loss.stage_weights", self.stage_weights, "3 weights >= 0 (one per stage)")


@dataclass(frozen=True)
class TrainConfig:
    """The training loop: length, batch, seeds, logging, checkpoints, validation.

    Attributes:
      epochs: training epochs.
      batch_size: samples per device.
      global_batch_size: if set, the samples per step over all devices (must divide over them)
        instead of ``batch_size``.
      seed: initialisation and shuffling seed.
      log_every: TensorBoard scalars every that many iterations.
      image_every: TensorBoard images every that many iterations (0 = never).
      checkpoint_every: also checkpoint every that many iterations (0 = only at epoch ends).
      keep_checkpoints: how many of the latest checkpoints to keep (plus the best by
        validation), at least 1.
      validate_every: validate every that many epochs (and after the last; 0 = only then).
      validate_at_start: also validate the initial weights (iteration 0).
      max_val_batches: validate on at most that many batches (None = the whole split).
      max_steps: stop after that many iterations (None = ``epochs`` epochs).
      init_from: start from these weights (our checkpoint folder, an official ``.ckpt`` or a
        state_dict ``.npz``) with a fresh optimiser, e.g. BlendedMVS fine-tuning from DTU.
      output_dir: default run folder.
    """

    epochs: int = 16
    batch_size: int = 1
    global_batch_size: int | None = None
    seed: int = 0
    log_every: int = 20
    image_every: int = 200
    checkpoint_every: int = 0
    keep_checkpoints: int = 3
    validate_every: int = 1
    validate_at_start: bool = False
    max_val_batches: int | None = None
    max_steps: int | None = None
    init_from: str | None = None
    output_dir: str = "runs/ctmvsnet"

    def __post_init__(self):
        _require(self.epochs >= 1, "train.epochs", self.epochs, ">= 1")
        _require(self.batch_size >= 1, "train.batch_size", self.batch_size,
                 ">= 1 sample per device")
        _require(self.global_batch_size is None or self.global_batch_size >= 1,
                 "train.global_batch_size", self.global_batch_size, "None or >= 1")
        for name in ("log_every", "image_every", "checkpoint_every", "validate_every"):
            _require(getattr(self, name) >= 0, f"train.{name}", getattr(self, name), ">= 0")
        _require(self.keep_checkpoints >= 1, "train.keep_checkpoints", self.keep_checkpoints,
                 ">= 1 (the latest checkpoint is what --resume continues from)")
        _require(self.max_val_batches is None or self.max_val_batches >= 1,
                 "train.max_val_batches", self.max_val_batches, "None or >= 1")
        _require(self.max_steps is None or self.max_steps >= 1, "train.max_steps",
                 self.max_steps, "None or >= 1 iteration")


#: ``FusionConfig.method`` values.
Method = Literal["normal", "dynamic", "gipuma"]
METHODS: tuple[str, ...] = ("normal", "dynamic", "gipuma")


@dataclass(frozen=True)
class FusionConfig:
    """Thresholds of one fusion method (:mod:`ctmvs_jax.fusion`). The field defaults are
    CT-MVSNet's DTU ``normal`` fusion; :func:`fusion_preset` gives every official setting.

    Attributes:
      method: "normal", "dynamic" or "gipuma".
      conf_threshold: photometric threshold on the confidence map. normal / dynamic keep
        ``confidence > conf_threshold`` (official ``photo_mask``); gipuma zeroes depths with
        ``confidence < conf_threshold`` before fusing (official ``probability_filter``).
      thres_view: normal: minimum number of consistent source views; dynamic: the same count
        at the loosest level (the official code's leaked loop mask, see
        :func:`ctmvs_jax.fusion.dynamic.dynamic_view`).
      max_src_views: sources per reference taken from the front of each ``pairs`` entry.
      pix_threshold: normal: reprojection error bound in pixels (``dist < 1``).
      rel_depth_threshold: normal: relative depth difference bound (``< 0.01``).
      dynamic_levels: dynamic: the levels ``i``; level ``i`` uses ``i * dynamic_pix_step`` px
        and ``i * dynamic_rel_step`` relative depth and needs ``i`` consistent sources.
      dynamic_pix_step: dynamic: pixels per level (1/4 officially).
      dynamic_rel_step: dynamic: relative depth per level (1/1300 officially).
      disp_threshold: gipuma: bound on the disparity difference in pixels.
      num_consistent: gipuma: minimum number of consistent views.
      gipuma_all_views: gipuma: test against every other view of the scene (fusibile without
        view selection, as the official scripts run it); False uses the ``pairs`` sources.
      gipuma_subpixel: gipuma: lift a consistent view's point at the exact projected
        coordinates. False (default) is fusibile: the point is lifted from the *truncated*
        pixel ``(int)u, (int)v`` with the depth interpolated at ``(u, v)``, which biases the
        averaged points by up to a pixel footprint (small at DTU's 0.2-0.5 mm per pixel).
    """

    method: str = "normal"
    conf_threshold: float = 0.03
    thres_view: int = 5
    max_src_views: int = 10
    pix_threshold: float = 1.0
    rel_depth_threshold: float = 0.01
    dynamic_levels: tuple[int, ...] = tuple(range(2, 11))
    dynamic_pix_step: float = 1.0 / 4.0
    dynamic_rel_step: float = 1.0 / 1300.0
    disp_threshold: float = 0.25
    num_consistent: int = 3
    gipuma_all_views: bool = True
    gipuma_subpixel: bool = False

    def __post_init__(self):
        if self.method not in METHODS:
            raise ConfigError(f"fusion.method={self.method!r}: expected one of {METHODS}")
        if self.max_src_views < 1:
            raise ConfigError(f"fusion.max_src_views={self.max_src_views}: expected >= 1")
        if self.method == "dynamic" and not self.dynamic_levels:
            raise ConfigError("fusion.dynamic_levels=(): expected at least one level")
        if any(int(i) < 1 for i in self.dynamic_levels):
            raise ConfigError(f"fusion.dynamic_levels={self.dynamic_levels}: expected positive "
                              f"levels")
        # (a threshold <= 0 or NaN fused no point, silently)
        for name in ("pix_threshold", "rel_depth_threshold", "dynamic_pix_step",
                     "dynamic_rel_step", "disp_threshold"):
            value = getattr(self, name)
            _require(math.isfinite(value) and value > 0, f"fusion.{name}", value,
                     "a positive number")
        _require(math.isfinite(self.conf_threshold), "fusion.conf_threshold",
                 self.conf_threshold, "a finite number")
        for name in ("thres_view", "num_consistent"):
            _require(getattr(self, name) >= 0, f"fusion.{name}", getattr(self, name), ">= 0")


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation settings of ``eval.py`` (:func:`ctmvs_jax.evaluation.run_evaluation`) beyond
    the data and fusion sections.

    Attributes:
      batch_per_device: reference views per device in one forward.
      previews: write PNG previews of depth and confidence.
      stage_previews: also preview the three stage confidences.
      tnt_tau: Tanks and Temples F-score threshold (needs ``{scene}/{scene}.ply``; None = the
        toolbox's per-scene tau for the training scenes, no F-score for the others).
      random_seed: seed of the random weights used when no checkpoint is given.
      num_views: views per depth map in evaluation (reference + sources; None = the training
        ``data.num_views``); :func:`evaluation_config` applies it.
    """

    batch_per_device: int = 1
    previews: bool = True
    stage_previews: bool = False
    tnt_tau: float | None = None
    random_seed: int = 0
    num_views: int | None = None

    def __post_init__(self):
        _require(self.batch_per_device >= 1, "eval.batch_per_device", self.batch_per_device, ">= 1")
        _require(self.num_views is None or self.num_views >= 2, "eval.num_views", self.num_views,
                 "None or at least 2 (a reference and a source view)")
        _require(self.tnt_tau is None or self.tnt_tau > 0, "eval.tnt_tau", self.tnt_tau,
                 "None or a positive distance")


@dataclass(frozen=True)
class Config:
    """Everything a run needs: the model, the data, the optimiser, the loss, the training loop,
    fusion and evaluation. Presets: :func:`get_preset`; overrides ``section.field=value``:
    :func:`ctmvs_jax.overrides.apply_overrides`."""

    name: str = "dtu"
    model: CTMVSNetConfig = field(default_factory=CTMVSNetConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


#: The sections of :class:`Config` (its dataclass fields other than ``name``).
SECTIONS: dict[str, type] = {"model": CTMVSNetConfig, "data": DataConfig, "optim": OptimConfig,
                             "loss": LossConfig, "train": TrainConfig, "fusion": FusionConfig,
                             "eval": EvalConfig}

#: Before the optimiser and the loss had their own sections their fields were ``train.*``:
#: ``{old train field: new section}`` (overrides and stored run configs are mapped through it).
MOVED_TRAIN_FIELDS: dict[str, str] = {
    **{f.name: "optim" for f in dataclasses.fields(OptimConfig)},
    **{f.name: "loss" for f in dataclasses.fields(LossConfig)},
}


def upgrade_config_dict(stored: Mapping[str, Any]) -> dict[str, Any]:
    """A stored ``dataclasses.asdict(Config)`` (e.g. a checkpoint's ``meta["config"]``) in the
    current layout: ``train.lr`` etc. of configs written before the optimiser / loss sections
    moved to ``optim.*`` / ``loss.*``. Unknown keys are kept (the caller decides)."""
    out = {key: dict(value) if isinstance(value, Mapping) else value
           for key, value in stored.items()}
    train = out.get("train", {})
    for name, section in MOVED_TRAIN_FIELDS.items():
        if isinstance(train, dict) and name in train:
            out.setdefault(section, {}).setdefault(name, train.pop(name))
    return out
