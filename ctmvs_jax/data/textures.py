"""Textures for the synthetic scenes: real photographs bundled with installed packages
(scikit-image's sample images, matplotlib's Grace Hopper portrait) and procedural patterns.

The atlas is a float32 ``[T, S, S, 3]`` array in [0, 1], built once per process (cached) and
identical on every machine: the photographs are files inside the wheels, the procedural textures
come from a fixed seed.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

# scikit-image sample images that ship inside its wheel (no download): colour and grey.
SKIMAGE_COLOR = ("astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field",
                 "immunohistochemistry")
SKIMAGE_GREY = ("brick", "gravel", "grass", "camera", "moon")
NUM_PROCEDURAL = 5

__all__ = ["texture_atlas", "texture_names", "square_resize"]


def square_resize(image: np.ndarray, size: int) -> np.ndarray:
    """The centred square crop of ``image [H, W, ...]``, resized (area filter) to ``size x size``."""
    h, w = image.shape[:2]
    s = min(h, w)
    y, x = (h - s) // 2, (w - s) // 2
    crop = image[y:y + s, x:x + s]
    return cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA)


def _photographs(size: int) -> list[tuple[str, np.ndarray]]:
    try:
        import skimage.data as skdata
    except ImportError as err:  # pragma: no cover - scikit-image is a declared dependency
        raise ImportError("ctmvs_jax.data.synthetic textures its scenes with scikit-image's "
                          "bundled photographs: pip install scikit-image") from err
    photos = []
    for name in SKIMAGE_COLOR:
        img = np.asarray(getattr(skdata, name)())[..., :3]
        photos.append((name, square_resize(img, size).astype(np.float32) / 255.0))
    for name in SKIMAGE_GREY:
        img = np.asarray(getattr(skdata, name)()).astype(np.float32) / 255.0
        photos.append((name, np.repeat(square_resize(img, size)[..., None], 3, axis=2)))
    try:
        from matplotlib import cbook
        with cbook.get_sample_data("grace_hopper.jpg") as f:
            data = np.frombuffer(f.read(), np.uint8)
        img = cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        photos.append(("grace_hopper", square_resize(img, size).astype(np.float32) / 255.0))
    except Exception:  # noqa: BLE001 - matplotlib's sample data is optional
        pass
    return photos


def _value_noise(rng: np.random.Generator, size: int, octaves: int = 5) -> np.ndarray:
    """Tileable multi-octave value noise in [0, 1], ``[size, size]``."""
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = 4 * 2 ** o
        grid = rng.random((cells, cells)).astype(np.float32)
        wrapped = np.pad(grid, 2, mode="wrap")
        up = cv2.resize(wrapped, ((cells + 4) * size // cells,) * 2, interpolation=cv2.INTER_CUBIC)
        off = 2 * size // cells
        out += amp * up[off:off + size, off:off + size]
        total += amp
        amp *= 0.55
    out /= total
    return (out - out.min()) / max(float(out.max() - out.min()), 1e-6)


def _procedural(size: int) -> list[tuple[str, np.ndarray]]:
    rng = np.random.default_rng(20240101)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    textures = []
    for k in range(NUM_PROCEDURAL):
        noise = _value_noise(rng, size)
        colors = rng.random((2, 3)).astype(np.float32)
        if k % 3 == 0:  # coloured marble
            pattern = 0.5 + 0.5 * np.sin(2 * np.pi * (6 * xx + 4 * noise))
        elif k % 3 == 1:  # noisy checkerboard
            pattern = ((np.floor(8 * xx) + np.floor(8 * yy)) % 2) * 0.7 + 0.3 * noise
        else:  # plain multi-scale noise
            pattern = noise
        tex = colors[0] * pattern[..., None] + colors[1] * (1 - pattern[..., None])
        textures.append((f"procedural_{k}", np.clip(tex, 0, 1).astype(np.float32)))
    return textures


@functools.lru_cache(maxsize=4)
def _atlas(size: int) -> tuple[tuple[str, ...], np.ndarray]:
    items = _photographs(size) + _procedural(size)
    names = tuple(n for n, _ in items)
    atlas = np.stack([t for _, t in items]).astype(np.float32)
    atlas.setflags(write=False)
    return names, atlas


def texture_atlas(size: int = 256) -> np.ndarray:
    """All textures as float32 ``[T, size, size, 3]`` in [0, 1] (photographs first)."""
    return _atlas(size)[1]


def texture_names(size: int = 256) -> tuple[str, ...]:
    """Names of the atlas entries, in order."""
    return _atlas(size)[0]
