"""Typed configuration: the model, the data and the training recipe, with named presets.

Every number the network needs comes from :class:`CTMVSNetConfig`; the defaults are the official
CT-MVSNet values (``../shared/REFERENCE.md``). Presets (:func:`get_preset`) bundle model, data and
training settings for ``dtu``, ``blendedmvs``, ``tnt`` and ``synthetic``; command-line flags
override single fields (:func:`apply_overrides`).
"""

from __future__ import annotations

import ast
import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

AttentionKind = Literal["self", "cross"]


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
      remat_cost_regularizer: wrap the 3D U-Nets in ``jax.checkpoint`` to save memory. On
        XLA:CPU it saves little (13.6 -> 13.3 GB, 4 % slower, N=5 at 512x640): XLA:CPU drops
        the optimisation barriers that keep a recomputation in the backward pass.
      remat_feature_heads: recompute FeatureNet's deformable heads (DCN offsets, bilinear tables,
        BatchNorm activations) in the backward pass instead of keeping them: they are the
        largest full-resolution activations of the training step.
      remat_view_costs: recompute each source view's warped features and weighted squared
        difference in the backward pass, so training memory does not grow with the number of
        views (the fold's carry is the only per-stage volume kept).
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
            if depth % 8:
                raise ValueError(
                    f"CTMVSNetConfig.ndepths[{stage}]={depth}: the 3D U-Net halves the depth axis "
                    f"three times, so every stage needs a multiple of 8 hypotheses")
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

    @property
    def feature_channels(self) -> tuple[int, int, int]:
        """Channels of the FeatureNet output per stage: ``(4c, 2c, c)``."""
        c = self.feature_base_channels
        return (4 * c, 2 * c, c)

    @property
    def num_stages(self) -> int:
        return len(self.ndepths)


@dataclass(frozen=True)
class DataConfig:
    """Where the data is and how samples are formed.

    Attributes:
      dataset: one of "dtu", "dtu_eval", "blendedmvs", "tnt", "general".
      root: data set root folder.
      train_list / val_list / test_list: scan or scene list files (None = the packaged lists).
      num_views: views per sample (reference + sources).
      num_depth: depth planes of the full range (``depth_values`` length).
      interval_scale: multiplies the cam.txt depth interval.
      height / width: training crop size (multiples of 32).
      max_h / max_w: evaluation resize bound (sides made multiples of 32).
      light_idx: DTU evaluation lighting (-1 = all 7 for training, 3 = the test default).
      train_light_idx: lighting conditions of the DTU training loader: -1 = all 7 (official),
        k = only condition k.
      tnt_split: "intermediate" or "advanced"; tnt_cams: "cams" or "cams_1".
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


@dataclass(frozen=True)
class TrainConfig:
    """The optimisation recipe (the paper's / official train.sh values) and the loop's settings.

    Attributes:
      epochs: training epochs; lr: base learning rate.
      lr_milestones / lr_gamma: multiply the rate by ``lr_gamma`` from the first iteration of each
        milestone epoch (official ``--lrepochs 6,8,12:2``).
      warmup_iters / warmup_factor: linear warm-up from ``lr * warmup_factor`` over that many
        iterations (official ``WarmupMultiStepLR``).
      weight_decay: coupled L2 decay (``torch.optim.Adam(weight_decay=...)``, not AdamW).
      adam_b1 / adam_b2: Adam betas.
      batch_size: samples per device; global_batch_size: if set, the samples per step over all
        devices (must divide over them) instead.
      seed: initialisation, shuffling and RNG seed.
      ce_weight / fm_weight: the paper's lambda_1 = 2 and lambda_2 = 1.2 (0 disables FM).
      fm_clamp: ``(upsilon_1, upsilon_2)``: the paper's (0.6, 1.7); the official code uses
        (1.2, 3.5). fm_eps: the ratio's epsilon.
      stage_weights: per-stage weights of the loss (official ``dlossw`` 1, 1, 1).
      log_every / image_every: TensorBoard scalars / images every that many iterations.
      checkpoint_every: also checkpoint every that many iterations (0: only at epoch ends).
      keep_checkpoints: how many of the latest checkpoints to keep (plus the best by validation).
      validate_every: validate every that many epochs (and after the last).
      validate_at_start: also validate the initial weights (iteration 0).
      max_val_batches: validate on at most that many batches (None: the whole split).
      max_steps: stop after that many iterations (None: ``epochs`` epochs).
      init_from: start from these weights (our checkpoint folder, an official ``.ckpt`` or a
        state_dict ``.npz``) with a fresh optimiser, e.g. BlendedMVS fine-tuning from DTU.
      output_dir: default run folder.
    """

    epochs: int = 16
    lr: float = 1e-3
    lr_milestones: tuple[int, ...] = (6, 8, 12)
    lr_gamma: float = 0.5
    warmup_iters: int = 500
    warmup_factor: float = 1.0 / 3.0
    weight_decay: float = 1e-4
    adam_b1: float = 0.9
    adam_b2: float = 0.999
    batch_size: int = 1  # per device
    global_batch_size: int | None = None
    seed: int = 0
    ce_weight: float = 2.0
    fm_weight: float = 1.2
    fm_clamp: tuple[float, float] = (0.6, 1.7)
    fm_eps: float = 1e-8
    stage_weights: tuple[float, ...] = (1.0, 1.0, 1.0)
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


@dataclass(frozen=True)
class Config:
    """Everything a run needs: model, data, training."""

    name: str = "dtu"
    model: CTMVSNetConfig = field(default_factory=CTMVSNetConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


def get_preset(name: str) -> Config:
    """Named presets carrying the paper's values.

    - ``dtu``: train N=5 at 512x640, 192 planes, interval x1.06; eval N=5 at most 864x1152.
    - ``blendedmvs``: fine-tune N=4 at 576x768, lr 2e-4, x0.5 after epochs 6, 10, 14.
    - ``tnt``: N=10, interval x1.0, full resolution (long side 1920).
    - ``synthetic``: a CPU-sized setting for the generated scenes of :mod:`ctmvs_jax.data.synthetic`
      (N=3 at 128x160, 192 planes; a few hundred iterations).
    """
    model = CTMVSNetConfig()
    if name == "dtu":
        return Config(name, model, DataConfig(), TrainConfig())
    if name == "blendedmvs":
        return Config(
            name, model,
            DataConfig(dataset="blendedmvs", num_views=4, height=576, width=768, interval_scale=1.0),
            TrainConfig(lr=2e-4, lr_milestones=(6, 10, 14)))
    if name == "tnt":
        return Config(
            name, model,
            DataConfig(dataset="tnt", num_views=10, interval_scale=1.0, max_h=1088, max_w=1920,
                       light_idx=-1),
            TrainConfig())
    if name == "synthetic":
        return Config(
            name, model,
            DataConfig(dataset="dtu", num_views=3, height=128, width=160, max_h=128, max_w=160,
                       num_workers=2, prefetch=2),
            # ~340 iterations on `train.py --generate-synthetic` data (2 training scans x 8 views x
            # 7 lights = 112 samples per epoch), validated on 20 samples of the third scan.
            TrainConfig(epochs=3, warmup_iters=50, lr_milestones=(2,), log_every=10,
                        image_every=50, checkpoint_every=100, validate_at_start=True,
                        max_val_batches=20, output_dir="runs/synthetic"))
    raise ValueError(f"unknown preset {name!r}: expected one of dtu, blendedmvs, tnt, synthetic")


def parse_value(text: str, current: Any, where: str) -> Any:
    if isinstance(current, bool):
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"{where}: expected a boolean, got {text!r}")
    if isinstance(current, str) or current is None:
        if current is None and text.lower() == "none":
            return None
        try:
            value = ast.literal_eval(text)
            if current is None:
                return value
        except (ValueError, SyntaxError):
            pass
        return text
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError) as err:
        raise ValueError(f"{where}: cannot parse {text!r} as {type(current).__name__}") from err
    if isinstance(current, tuple):
        value = tuple(value) if isinstance(value, (list, tuple)) else (value,)
        return tuple(tuple(v) if isinstance(v, list) else v for v in value)
    if isinstance(current, float) and isinstance(value, int):
        value = float(value)
    if not isinstance(value, type(current)):
        raise ValueError(f"{where}: expected {type(current).__name__}, got {text!r}")
    return value


def apply_overrides(config: Config, overrides: list[str]) -> Config:
    """Apply ``section.field=value`` overrides, e.g. ``model.ndepths=(32,16,8)``, ``train.lr=5e-4``."""
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r}: expected section.field=value")
        key, text = item.split("=", 1)
        parts = key.strip().split(".")
        if len(parts) != 2 or parts[0] not in ("model", "data", "train"):
            raise ValueError(f"override {item!r}: expected model.<field>, data.<field> or train.<field>")
        section_name, field_name = parts
        section = getattr(config, section_name)
        names = {f.name for f in dataclasses.fields(section)}
        if field_name not in names:
            raise ValueError(
                f"override {item!r}: {type(section).__name__} has no field {field_name!r} "
                f"(fields: {', '.join(sorted(names))})")
        value = parse_value(text.strip(), getattr(section, field_name), f"override {key}")
        config = dataclasses.replace(
            config, **{section_name: dataclasses.replace(section, **{field_name: value})})
    return config
