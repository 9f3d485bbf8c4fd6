"""ctmvs_jax: CT-MVSNet (cross-scale transformer multi-view stereo) in JAX/Flax.

Building blocks (pure functions and Flax linen modules, channels-last internally):

- :mod:`ctmvs_jax.geometry`: ``warp_features`` (jit-compiled homography warp), projections,
  bilinear sampling, the cascade's depth hypotheses.
- :mod:`ctmvs_jax.layers`: PyTorch-exact BatchNorm, Conv/Deconv + BN + ReLU.
- :mod:`ctmvs_jax.deform_conv`: modulated deformable convolution (DCNv2).
- :mod:`ctmvs_jax.feature_net`: the FPN with deformable heads.
- :mod:`ctmvs_jax.attention`: linear attention, encoder layers, AMT.
- :mod:`ctmvs_jax.cost_volume`: adaptive-weight cost volume and DFGA.
- :mod:`ctmvs_jax.unet3d`: the 3D U-Net cost regulariser.
- :mod:`ctmvs_jax.model`: the ``CTMVSNet`` cascade.
- :mod:`ctmvs_jax.losses`: CE and the paper's FM loss (functional, batched, masked).
- :mod:`ctmvs_jax.convert`: official state_dict names and layouts <-> ours.
- :mod:`ctmvs_jax.weights`: the model's variables: init, templates, every weights file format,
  the fit check.
- :mod:`ctmvs_jax.predictor`: the compiled network over reference views (``Predictor``).
- :mod:`ctmvs_jax.scene_outputs`: a scan's output folder (official layout, manifest).
- :mod:`ctmvs_jax.evaluation`: scene -> depth maps -> fusion -> metrics.
- :mod:`ctmvs_jax.fusion`: depth-map fusion (``normal``, ``dynamic``, ``gipuma``, one module
  each); :mod:`ctmvs_jax.metrics`: DTU, T&T, depth errors, result tables;
  :mod:`ctmvs_jax.ply`: the PLY reader / writer; :mod:`ctmvs_jax.atomic`: atomic writes and
  the JSON writer.
- :mod:`ctmvs_jax.training` (also importable as :mod:`ctmvs_jax.train`), :mod:`ctmvs_jax.demo`:
  training, the shipped demo; :mod:`ctmvs_jax.cli`: the command lines; :mod:`ctmvs_jax.config` and
  :mod:`ctmvs_jax.overrides`: the settings.
"""

from ctmvs_jax.attention import AMT, AMTStage, EncoderLayer, LinearAttention, linear_attention
from ctmvs_jax.config import Config, CTMVSNetConfig, DataConfig, TrainConfig, get_preset
from ctmvs_jax.cost_volume import DFGA, DepthNet
from ctmvs_jax.deform_conv import DeformConv2d, deform_conv2d
from ctmvs_jax.feature_net import FeatureNet
from ctmvs_jax.geometry import compose_projection, warp_features
from ctmvs_jax.layers import BatchNorm
from ctmvs_jax.losses import LossWeights, cascade_loss, cross_entropy_loss, feature_metric_loss
from ctmvs_jax.model import CTMVSNet, depth_from_probability
from ctmvs_jax.unet3d import CostRegNet

__version__ = "0.1.0"

__all__ = [
    "AMT", "AMTStage", "BatchNorm", "Config", "CTMVSNet", "CTMVSNetConfig", "CostRegNet", "DFGA",
    "DataConfig", "DeformConv2d", "DepthNet", "EncoderLayer", "FeatureNet", "LinearAttention",
    "LossWeights", "TrainConfig", "cascade_loss", "compose_projection", "cross_entropy_loss",
    "deform_conv2d", "depth_from_probability", "feature_metric_loss", "get_preset",
    "linear_attention", "warp_features",
]
