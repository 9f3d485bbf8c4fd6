"""On-the-fly synthetic training data: deterministic per seed, fresh scenes every epoch, held-out
validation seeds, geometry consistent with the projection matrices, and the pipeline hook."""

import numpy as np
import pytest

from ctmvs_jax.data import Pipeline
from ctmvs_jax.data.render import SUPERSAMPLE
from ctmvs_jax.data.samples import STAGES
from ctmvs_jax.data.stream import DTU_SWEEP, SyntheticStream, stream_seed

H, W, N = 64, 96, 3


@pytest.fixture(scope="module")
def stream():
    return SyntheticStream(N, H, W, length=6)


def test_samples_are_deterministic_per_seed(stream):
    a, b = stream[2], SyntheticStream(N, H, W, length=6)[2]
    for key in ("images", "depth_values"):
        np.testing.assert_array_equal(a[key], b[key])
    np.testing.assert_array_equal(a["depth"]["stage3"], b["depth"]["stage3"])
    assert not np.array_equal(stream[3]["images"], a["images"])


def test_images_are_supersampled_and_depths_are_the_pixel_centres(stream):
    point_sampled = SyntheticStream(N, H, W, length=6, supersample=1)[2]
    sample = stream[2]
    assert stream.supersample == SUPERSAMPLE > 1
    np.testing.assert_array_equal(sample["depth"]["stage3"], point_sampled["depth"]["stage3"])
    np.testing.assert_array_equal(sample["src_depths"]["stage3"],
                                  point_sampled["src_depths"]["stage3"])
    # The same scene and exposure; the box filter changes the textured pixels only slightly.
    difference = np.abs(sample["images"] - point_sampled["images"])
    assert 0.002 < difference.mean() < 0.05


def test_shapes_ranges_and_masks(stream):
    sample = stream[0]
    assert sample["images"].shape == (N, 3, H, W) and sample["images"].dtype == np.float32
    assert 0.0 <= sample["images"].min() and sample["images"].max() <= 1.0
    dv = sample["depth_values"]
    assert dv.shape == (192,) and np.all(np.diff(dv) > 0)
    for stage, scale in zip(STAGES, (4, 2, 1)):
        depth, mask = sample["depth"][stage], sample["mask"][stage]
        assert depth.shape == (H // scale, W // scale)
        assert sample["src_depths"][stage].shape == (N - 1, H // scale, W // scale)
        inside = (depth >= dv[0]) & (depth <= dv[0] + (dv[1] - dv[0]) * 192)
        np.testing.assert_array_equal(mask > 0.5, inside)
    assert sample["mask"]["stage3"].mean() > 0.3  # the rig is re-aimed until enough is visible


def test_epochs_see_fresh_scenes_and_validation_is_held_out(stream):
    first = stream.epoch_item(0, 1)
    np.testing.assert_array_equal(first["images"], stream[1]["images"])
    assert not np.array_equal(stream.epoch_item(1, 1)["images"], first["images"])
    val = SyntheticStream(N, H, W, split="val", length=4)
    np.testing.assert_array_equal(val.epoch_item(0, 1)["images"], val.epoch_item(5, 1)["images"])
    train_seeds = {stream_seed("train", i) for i in range(10_000)}
    assert not train_seeds & {stream_seed("val", i) for i in range(100)}


def test_depths_agree_with_the_projection_matrices(stream):
    """Lift the reference GT depth with its stage-3 matrices, project into source 1, and compare
    with source 1's own GT depth there (wrong intrinsic scaling or pose convention fails)."""
    sample = stream[4]
    proj = sample["proj_matrices"]["stage3"]
    depth = sample["depth"]["stage3"]
    src_depth = sample["src_depths"]["stage3"][0]
    k_ref, e_ref = proj[0, 1, :3, :3].astype(np.float64), proj[0, 0].astype(np.float64)
    k_src, e_src = proj[1, 1, :3, :3].astype(np.float64), proj[1, 0].astype(np.float64)
    ys, xs = np.nonzero(sample["mask"]["stage3"] > 0.5)
    cam = np.linalg.inv(k_ref) @ np.stack([xs, ys, np.ones_like(xs)]) * depth[ys, xs]
    world = np.linalg.inv(e_ref) @ np.vstack([cam, np.ones(len(xs))])
    src = e_src @ world
    uvw = k_src @ src[:3]
    u, v = np.round(uvw[0] / uvw[2]).astype(int), np.round(uvw[1] / uvw[2]).astype(int)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    observed = src_depth[v[inside], u[inside]]
    close = np.abs(observed - src[2][inside]) < 0.02 * src[2][inside]
    assert inside.mean() > 0.3 and close.mean() > 0.6  # occlusions and pixel rounding aside


def test_sweeps_mix_dtu_and_fitted_ranges():
    stream = SyntheticStream(N, 32, 32, length=12)
    starts = {round(float(stream[i]["depth_values"][0]), 3) for i in range(12)}
    assert DTU_SWEEP[0] in starts and len(starts) > 2


def test_pipeline_asks_the_stream_for_the_epoch(stream):
    pipe = Pipeline(stream, batch_size_per_device=1, num_workers=1, shuffle=False)
    first = [b["images"] for b in pipe]
    second = [b["images"] for b in pipe]
    assert len(first) == len(second) == 6
    np.testing.assert_array_equal(first[0][0, 0], stream.epoch_item(0, 0)["images"])
    np.testing.assert_array_equal(second[0][0, 0], stream.epoch_item(1, 0)["images"])


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="multiples of 32"):
        SyntheticStream(3, 60, 96)
    with pytest.raises(ValueError, match="split"):
        SyntheticStream(3, 64, 96, split="test")


def test_stream_seed_moves_training_scenes_only():
    """``data.stream_seed`` gives a run training scenes another run never saw, keeps the
    validation scenes, and is bounded so that training seeds never reach validation's."""
    import dataclasses

    from ctmvs_jax.config import ConfigError, get_preset
    from ctmvs_jax.data.datasets import build_dataset
    from ctmvs_jax.data.stream import MAX_BASE_SEED, VAL_SEED_BASE

    data = dataclasses.replace(get_preset("synthetic").data, stream_seed=3)
    assert build_dataset(data, "train").base_seed == 3
    val = SyntheticStream(N, H, W, split="val", length=1, base_seed=3)
    np.testing.assert_array_equal(val[0]["images"],
                                  SyntheticStream(N, H, W, split="val", length=1)[0]["images"])
    seen = range(data.stream_length * 40)  # 40 epochs of the preset
    assert not {stream_seed("train", i, 3) for i in seen} & {stream_seed("train", i) for i in seen}
    assert stream_seed("train", 10_000_000, MAX_BASE_SEED - 1) < VAL_SEED_BASE
    with pytest.raises(ValueError, match="data.stream_seed"):
        build_dataset(dataclasses.replace(data, stream_seed=MAX_BASE_SEED), "train")
    with pytest.raises(ConfigError, match="data.stream_seed"):
        dataclasses.replace(data, stream_seed=-1)
