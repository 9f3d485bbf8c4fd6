"""Z-buffer rasterisation of textured triangle meshes (numpy): the second, independent renderer.

The training stream and the demo render analytic solids by ray casting with Lambertian
shading (:mod:`ctmvs_jax.data.render`). This module shares nothing with it but the camera
convention: it rasterises triangle meshes (any shape, e.g. :mod:`trimesh`'s), interpolates
per-corner normals, textures surfaces by triplanar or planar projection, lights them with a
key light that casts shadows (an orthographic shadow map), a fill light, a sky / ground
ambient term and Blinn-Phong highlights (view-dependent, so not photo-consistent across views,
as real surfaces are not), and integrates each pixel over an ``s x s`` grid of samples (any
``s``). Scenes rendered this way (:mod:`ctmvs_jax.data.mesh_scenes`) test whether a network
trained on the analytic renderer does multi-view stereo or has learned that renderer.

Conventions (as :mod:`ctmvs_jax.data.render`, whose ``supersampled_intrinsic`` it shares, and
:func:`ctmvs_jax.data.cameras.project`): pixel ``(u, v)`` has its centre at integer coordinates, cameras are OpenCV pinholes (world-to-camera ``[4, 4]``, intrinsic ``[3, 3]``),
depth is camera z in mm, 0 where no surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import cameras as cam
from .render import supersampled_intrinsic

CANDIDATES_PER_CHUNK = 1 << 22  # (pixel, triangle) pairs tested at once: ~0.3 GB of temporaries
NEAR = 1.0  # mm: triangles with a corner closer to the camera than this are not drawn

__all__ = ["Mesh", "Lighting", "ShadowMap", "rasterize", "render_mesh_view"]


@dataclass(frozen=True)
class Mesh:
    """Triangles with per-corner normals and per-face materials (``F`` faces, ``M`` materials).

    Attributes:
      vertices: float64 ``[V, 3]`` world positions (mm); faces: int64 ``[F, 3]``.
      corner_normals: float64 ``[F, 3, 3]`` unit normal at each face corner (smooth or flat).
      material: int64 ``[F]`` material of each face.
      texture: int64 ``[M]`` index into the texture stack; tint: float64 ``[M, 3]``.
      to_texture: float64 ``[M, 4, 4]`` world -> texture space (one unit = one texture repeat).
      planar: bool ``[M]``: texture by the texture space's xy plane (a floor) instead of
        triplanar blending.
      specular: float64 ``[M]`` highlight strength; shininess: float64 ``[M]`` Blinn-Phong exponent.
    """

    vertices: np.ndarray
    faces: np.ndarray
    corner_normals: np.ndarray
    material: np.ndarray
    texture: np.ndarray
    tint: np.ndarray
    to_texture: np.ndarray
    planar: np.ndarray
    specular: np.ndarray
    shininess: np.ndarray


@dataclass(frozen=True)
class Lighting:
    """One lighting condition: unit directions *towards* the lights, linear RGB intensities."""

    key_direction: np.ndarray  # [3], casts shadows
    key_color: np.ndarray  # [3]
    fill_direction: np.ndarray  # [3], no shadows
    fill_color: np.ndarray  # [3]
    sky: np.ndarray  # [3] ambient from above (+z)
    ground: np.ndarray  # [3] ambient from below
    background: np.ndarray  # [3] where no surface is hit


def rasterize(points: np.ndarray, depth: np.ndarray, faces: np.ndarray, height: int, width: int,
              perspective: bool = True):
    """Visibility of triangles on a pixel grid with a depth test.

    Args:
      points: float64 ``[V, 2]`` vertex positions in pixels (centres at integers).
      depth: float64 ``[V]`` vertex depth (camera z for ``perspective``, else any linear depth).
      faces: int ``[F, 3]``.
      perspective: interpolate with perspective correction (``1 / z`` is affine on screen).

    Returns:
      ``(face [H, W] int64 (-1 = none), weights [H, W, 3] float64 barycentric weights of the
      face's corners on the surface, depth [H, W] float64 (inf = none))``.
    """
    tri = points[faces]  # [F, 3, 2]
    tri_depth = depth[faces]  # [F, 3]
    keep = np.all(tri_depth > NEAR, axis=1) if perspective else np.ones(len(faces), bool)
    (ax, ay), (bx, by), (cx, cy) = (tri[:, k].T for k in range(3))
    area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    keep &= np.abs(area) > 1e-12
    x0 = np.clip(np.ceil(tri[..., 0].min(1)), 0, width)
    x1 = np.clip(np.floor(tri[..., 0].max(1)), -1, width - 1)
    y0 = np.clip(np.ceil(tri[..., 1].min(1)), 0, height)
    y1 = np.clip(np.floor(tri[..., 1].max(1)), -1, height - 1)
    box_w = np.where(keep, np.maximum(x1 - x0 + 1, 0), 0).astype(np.int64)
    box_h = np.where(keep, np.maximum(y1 - y0 + 1, 0), 0).astype(np.int64)
    count = box_w * box_h
    best_depth = np.full(height * width, np.inf)
    best_face = np.full(height * width, -1, np.int64)
    best_weights = np.zeros((height * width, 3))
    ends = np.cumsum(count)
    start = 0
    while start < len(faces):  # chunks of faces with at most CANDIDATES_PER_CHUNK pairs
        base = ends[start - 1] if start else 0
        stop = max(start + 1, int(np.searchsorted(ends, base + CANDIDATES_PER_CHUNK, "right")))
        idx = np.arange(start, min(stop, len(faces)))
        start = idx[-1] + 1
        n = count[idx]
        if n.sum() == 0:
            continue
        f = np.repeat(idx, n)
        local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        px = x0[f] + local % box_w[f]
        py = y0[f] + local // box_w[f]
        # Edge functions: weight of corner k is the signed area opposite it over the whole.
        w0 = ((bx[f] - px) * (cy[f] - py) - (by[f] - py) * (cx[f] - px)) / area[f]
        w1 = ((cx[f] - px) * (ay[f] - py) - (cy[f] - py) * (ax[f] - px)) / area[f]
        w2 = 1.0 - w0 - w1
        inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
        f, px, py = f[inside], px[inside], py[inside]
        w = np.stack([w0[inside], w1[inside], w2[inside]], 1)
        if perspective:  # 1/z is affine in screen space; attributes are affine in w_k / z_k
            q = w / tri_depth[f]
            inv = q.sum(1)
            z, w = 1.0 / inv, q / inv[:, None]
        else:
            z = (w * tri_depth[f]).sum(1)
        pix = (py * width + px).astype(np.int64)
        order = np.lexsort((z, pix))  # by pixel, nearest first
        first = order[np.r_[True, pix[order][1:] != pix[order][:-1]]]
        pix, z = pix[first], z[first]
        closer = z < best_depth[pix]
        pix = pix[closer]
        best_depth[pix], best_face[pix] = z[closer], f[first][closer]
        best_weights[pix] = w[first][closer]
    return (best_face.reshape(height, width), best_weights.reshape(height, width, 3),
            best_depth.reshape(height, width))


def _project(mesh: Mesh, intrinsic: np.ndarray, extrinsic: np.ndarray):
    """Vertex pixels ``[V, 2]`` and camera depths ``[V]`` (vertices behind the camera or on its
    plane get inf / NaN pixels: :func:`rasterize` drops their faces by depth)."""
    u, v, z = cam.project(mesh.vertices, intrinsic, extrinsic)
    return np.stack([u, v], axis=1), z


def _light_basis(direction: np.ndarray) -> np.ndarray:
    """Rows: two axes across the light's rays and the direction towards the light."""
    d = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    a = np.cross(d, helper)
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(d, a), d])


class ShadowMap:
    """Orthographic depth map seen from the key light; ``lit(points)`` in [0, 1] (3x3 PCF)."""

    def __init__(self, mesh: Mesh, direction: np.ndarray, resolution: int = 1024):
        self.basis = _light_basis(direction)
        proj = mesh.vertices @ self.basis.T  # [V, 3]: across, across, height towards the light
        self.lo = proj[:, :2].min(0) - 1.0
        self.scale = (resolution - 1) / max(float((proj[:, :2].max(0) + 1.0 - self.lo).max()), 1e-6)
        self.resolution = resolution
        pix = (proj[:, :2] - self.lo) * self.scale
        # Depth along the light's rays: farther from the light = larger.
        _, _, depth = rasterize(pix, -proj[:, 2], mesh.faces, resolution, resolution,
                                perspective=False)
        self.depth = depth
        self.texel = 1.0 / self.scale  # mm per shadow-map texel

    def lit(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        proj = points @ self.basis.T
        pix = (proj[:, :2] - self.lo) * self.scale
        depth = -proj[:, 2]
        cos = np.clip(np.abs(normals @ self.basis[2]), 0.05, 1.0)
        bias = self.texel * (1.5 + 2.0 * np.sqrt(1.0 - cos ** 2) / cos)  # slope-scaled
        texel = np.round(pix).astype(np.int64)
        lit = np.zeros(len(points))
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                x = np.clip(texel[:, 0] + dx, 0, self.resolution - 1)
                y = np.clip(texel[:, 1] + dy, 0, self.resolution - 1)
                lit += depth <= self.depth[y, x] + bias
        return lit / 9.0


def _sample(texture: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear, wrapping lookup of ``[S, S, 3]`` at texture coordinates (one unit = one repeat)."""
    size = texture.shape[0]
    x, y = np.mod(u, 1.0) * size - 0.5, np.mod(v, 1.0) * size - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64) % size, y0.astype(np.int64) % size
    x1, y1 = (x0 + 1) % size, (y0 + 1) % size
    top = texture[y0, x0] * (1 - fx) + texture[y0, x1] * fx
    bottom = texture[y1, x0] * (1 - fx) + texture[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def _albedo(mesh: Mesh, textures: np.ndarray, material: np.ndarray, points: np.ndarray,
            normals: np.ndarray) -> np.ndarray:
    out = np.zeros((len(points), 3))
    for m in np.unique(material):
        sel = material == m
        frame = mesh.to_texture[m]
        p = points[sel] @ frame[:3, :3].T + frame[:3, 3]
        tex = textures[mesh.texture[m]]
        if mesh.planar[m]:
            color = _sample(tex, p[:, 0], p[:, 1])
        else:  # triplanar: three projections blended by how squarely the surface faces each
            n = normals[sel] @ frame[:3, :3].T
            weight = np.abs(n) ** 4
            weight /= np.maximum(weight.sum(1, keepdims=True), 1e-12)
            color = (weight[:, :1] * _sample(tex, p[:, 1], p[:, 2])
                     + weight[:, 1:2] * _sample(tex, p[:, 0], p[:, 2])
                     + weight[:, 2:] * _sample(tex, p[:, 0], p[:, 1]))
        out[sel] = color * mesh.tint[m]
    return out


def render_mesh_view(mesh: Mesh, textures: np.ndarray, lighting: Lighting, intrinsic: np.ndarray,
                     extrinsic: np.ndarray, height: int, width: int, supersample: int = 4,
                     shadow_map: ShadowMap | None = None):
    """Render one view.

    Args:
      mesh: the scene; textures: float ``[T, S, S, 3]`` linear RGB in [0, 1].
      intrinsic: ``[3, 3]`` at ``height x width``; extrinsic: ``[4, 4]`` world-to-camera.
      supersample: samples per pixel side (any ``s >= 1``); the image is their mean.
      shadow_map: the key light's (built once per scene and lighting; built here if None).

    Returns:
      ``(depth float32 [H, W] at the pixel centres (0 = no surface), linear radiance float32
      [H, W, 3])``.
    """
    if supersample < 1:
        raise ValueError(f"render_mesh_view: supersample must be >= 1, got {supersample}")
    pix, z = _project(mesh, intrinsic, extrinsic)
    _, _, centre_depth = rasterize(pix, z, mesh.faces, height, width)
    fine_pix, _ = _project(mesh, supersampled_intrinsic(intrinsic, supersample), extrinsic)
    fh, fw = height * supersample, width * supersample
    face, weights, _ = rasterize(fine_pix, z, mesh.faces, fh, fw)
    face, weights = face.reshape(-1), weights.reshape(-1, 3)
    hit = face >= 0
    f, w = face[hit], weights[hit]
    points = np.einsum("nk,nkc->nc", w, mesh.vertices[mesh.faces[f]])
    normals = np.einsum("nk,nkc->nc", w, mesh.corner_normals[f])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    view = cam.camera_centers(extrinsic) - points
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    normals *= np.where((normals * view).sum(1) < 0, -1.0, 1.0)[:, None]  # face the camera
    material = mesh.material[f]
    albedo = _albedo(mesh, textures, material, points, normals)
    if shadow_map is None:
        shadow_map = ShadowMap(mesh, lighting.key_direction)
    lit = shadow_map.lit(points, normals)
    radiance = albedo * (lighting.ground + (lighting.sky - lighting.ground)
                         * (0.5 + 0.5 * normals[:, 2:3]))
    for direction, color, shadow in ((lighting.key_direction, lighting.key_color, lit),
                                     (lighting.fill_direction, lighting.fill_color, None)):
        d = direction / np.linalg.norm(direction)
        cos = np.maximum(normals @ d, 0.0) * (1.0 if shadow is None else shadow)
        radiance += albedo * color * cos[:, None]
        half = d + view
        half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-12)
        spec = np.maximum((normals * half).sum(1), 0.0) ** mesh.shininess[material]
        radiance += (mesh.specular[material] * spec * (cos > 0))[:, None] * color
    image = np.tile(np.asarray(lighting.background, np.float64), (fh * fw, 1))
    image[hit] = radiance
    image = image.reshape(height, supersample, width, supersample, 3).mean(axis=(1, 3))
    depth = np.where(np.isfinite(centre_depth), centre_depth, 0.0)
    return depth.astype(np.float32), image.astype(np.float32)
