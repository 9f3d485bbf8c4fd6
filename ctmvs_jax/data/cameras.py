"""Camera geometry on the data side (numpy): camera rigs, projection, depth reprojection and the
MVSNet view-selection score that ``pair.txt`` files are built from.

Conventions (those of the MVSNet files and of the model's warp): extrinsics are 4x4
world-to-camera (OpenCV axes: x right, y down, z forward); intrinsics are 3x3; pixel centres sit
on integer coordinates, so pixel ``(u, v)`` looks along ``K^-1 [u, v, 1]``; depth is the camera
z coordinate (not the distance along the ray).
"""

from __future__ import annotations

import numpy as np

# MVSNet's view-selection score (colmap2mvsnet.py): a Gaussian of the triangulation angle around
# theta0 degrees, narrower below it (sigma1) than above (sigma2).
THETA0, SIGMA1, SIGMA2 = 5.0, 1.0, 10.0

__all__ = [
    "axis_rotation", "look_at", "dtu_like_ring", "camera_centers", "pixel_grid", "backproject", "project",
    "reproject_depth", "warp_image", "view_selection_scores", "select_views", "point_visibility",
]


def axis_rotation(axis: int, angle: float) -> np.ndarray:
    """The ``[3, 3]`` rotation by ``angle`` (radians, right-handed) about world axis ``axis``
    (0 = x, 1 = y, 2 = z)."""
    c, s = np.cos(angle), np.sin(angle)
    if axis == 0:
        return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])
    if axis == 1:
        return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])
    if axis == 2:
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    raise ValueError(f"axis_rotation: axis must be 0, 1 or 2, got {axis}")


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera 4x4 of a camera at ``eye`` looking at ``target`` (OpenCV axes, y down).

    ``up`` is the world direction that appears upwards in the image.
    """
    eye = np.asarray(eye, np.float64)
    forward = np.asarray(target, np.float64) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, np.float64))
    if np.linalg.norm(right) < 1e-9:
        raise ValueError(f"look_at: viewing direction {forward} is parallel to up={up}")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rot = np.stack([right, down, forward])
    ext = np.eye(4)
    ext[:3, :3] = rot
    ext[:3, 3] = -rot @ eye
    return ext


def dtu_like_ring(num_views: int, height: int, width: int, distance: float = 650.0,
                  target=(0.0, 0.0, 40.0), elevations=(15.0, 45.0), azimuth_step: float = 12.0,
                  focal_ratio: float = 1446.0 / 640.0) -> tuple[np.ndarray, np.ndarray]:
    """A DTU-like camera rig: rows of cameras on a spherical cap facing ``target``.

    DTU's robot arm places 49 cameras in rows on a sphere section about 0.5-0.9 m from the object;
    this rig puts ``num_views`` cameras in ``round(sqrt(num_views / 2))`` rows between the two
    ``elevations`` (degrees above the ground plane z = 0), ``azimuth_step`` degrees apart within
    a row, all on the -y side, ordered row by row in a serpentine (as DTU numbers its views).
    The focal length is ``focal_ratio * width`` (DTU's 1446 px at 640 px wide), the principal
    point the image centre.

    Returns:
      ``(intrinsics [V, 3, 3], extrinsics [V, 4, 4])`` float32, for images of ``height x width``.
    """
    if num_views < 1:
        raise ValueError(f"dtu_like_ring: expected num_views >= 1, got {num_views}")
    rows = max(1, int(round(np.sqrt(num_views / 2.0))))
    counts = [num_views // rows + (1 if r < num_views % rows else 0) for r in range(rows)]
    elev = np.linspace(elevations[0], elevations[1], rows) if rows > 1 else [np.mean(elevations)]
    target = np.asarray(target, np.float64)
    exts = []
    for r, (n, e) in enumerate(zip(counts, elev)):
        az = -90.0 + (np.arange(n) - (n - 1) / 2.0) * azimuth_step
        if r % 2:
            az = az[::-1]
        for a in az:
            a_rad, e_rad = np.radians(a), np.radians(e)
            eye = target + distance * np.array(
                [np.cos(e_rad) * np.cos(a_rad), np.cos(e_rad) * np.sin(a_rad), np.sin(e_rad)])
            exts.append(look_at(eye, target))
    focal = focal_ratio * width
    k = np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]])
    intr = np.repeat(k[None], num_views, axis=0)
    return intr.astype(np.float32), np.stack(exts).astype(np.float32)


def camera_centers(extrinsics: np.ndarray) -> np.ndarray:
    """Camera centres ``-R^T t`` of world-to-camera ``[..., 4, 4]`` matrices -> ``[..., 3]``."""
    e = np.asarray(extrinsics, np.float64)
    rot, t = e[..., :3, :3], e[..., :3, 3]
    return -np.einsum("...ji,...j->...i", rot, t)


def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixel coordinates ``(u [H, W], v [H, W])`` (pixel centres on integers)."""
    v, u = np.mgrid[0:height, 0:width]
    return u.astype(np.float64), v.astype(np.float64)


def backproject(depth: np.ndarray, intrinsic: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
    """World points ``[H, W, 3]`` (float64) of a depth map ``[H, W]`` seen by a camera."""
    h, w = depth.shape
    u, v = pixel_grid(h, w)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(np.asarray(intrinsic, np.float64)).T
    cam = rays * depth[..., None]
    inv = np.linalg.inv(np.asarray(extrinsic, np.float64))
    return cam @ inv[:3, :3].T + inv[:3, 3]


def project(points: np.ndarray, intrinsic: np.ndarray, extrinsic: np.ndarray):
    """Project world points ``[..., 3]``: returns ``(u, v, z)`` each ``[...]`` (float64)."""
    e = np.asarray(extrinsic, np.float64)
    cam = np.asarray(points, np.float64) @ e[:3, :3].T + e[:3, 3]
    pix = cam @ np.asarray(intrinsic, np.float64).T
    z = pix[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return pix[..., 0] / z, pix[..., 1] / z, cam[..., 2]


def _bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear lookup of ``image [H, W, ...]`` at float pixel coords; also a 'fully inside' mask."""
    h, w = image.shape[:2]
    inside = (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1)
    uc, vc = np.clip(u, 0, w - 1), np.clip(v, 0, h - 1)
    u0 = np.minimum(np.floor(uc).astype(np.int64), w - 2 if w > 1 else 0)
    v0 = np.minimum(np.floor(vc).astype(np.int64), h - 2 if h > 1 else 0)
    du, dv = uc - u0, vc - v0
    u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
    if image.ndim == 3:
        du, dv = du[..., None], dv[..., None]
    out = ((1 - du) * (1 - dv) * image[v0, u0] + du * (1 - dv) * image[v0, u1]
           + (1 - du) * dv * image[v1, u0] + du * dv * image[v1, u1])
    return out, inside


def reproject_depth(ref_depth: np.ndarray, ref_intrinsic: np.ndarray, ref_extrinsic: np.ndarray,
                    src_depth: np.ndarray, src_intrinsic: np.ndarray, src_extrinsic: np.ndarray):
    """Forward-backward depth check between two views (the fusion step's geometric test).

    Each reference pixel is lifted with ``ref_depth``, projected into the source view, lifted
    again with the source depth at that spot (nearest pixel: GT depth is not interpolated across
    edges), and projected back.

    Returns a dict of ``[H, W]`` arrays: ``u_src``, ``v_src`` (where the pixel lands in the
    source image), ``z_src`` (its depth in the source camera), ``src_depth_at`` (the source GT
    depth there, 0 outside), ``pixel_error`` (reprojection distance in reference pixels) and
    ``depth_error`` (relative depth difference after the round trip).
    """
    h, w = ref_depth.shape
    points = backproject(ref_depth, ref_intrinsic, ref_extrinsic)
    u_src, v_src, z_src = project(points, src_intrinsic, src_extrinsic)
    hs, ws = src_depth.shape
    ui, vi = np.round(u_src), np.round(v_src)
    inside = np.isfinite(ui) & np.isfinite(vi) & (ui >= 0) & (vi >= 0) & (ui <= ws - 1) & (vi <= hs - 1)
    ui = np.where(inside, ui, 0).astype(np.int64)
    vi = np.where(inside, vi, 0).astype(np.int64)
    d_src = np.where(inside, src_depth[vi, ui], 0.0)
    # Lift the source pixel (at the exact projected position) with the source depth, project back.
    src_rays = np.stack([u_src, v_src, np.ones_like(u_src)], -1) @ np.linalg.inv(
        np.asarray(src_intrinsic, np.float64)).T
    inv_src = np.linalg.inv(np.asarray(src_extrinsic, np.float64))
    world = (src_rays * d_src[..., None]) @ inv_src[:3, :3].T + inv_src[:3, 3]
    u_back, v_back, z_back = project(world, ref_intrinsic, ref_extrinsic)
    u, v = pixel_grid(h, w)
    with np.errstate(invalid="ignore", divide="ignore"):
        pixel_error = np.hypot(u_back - u, v_back - v)
        depth_error = np.abs(z_back - ref_depth) / ref_depth
    bad = ~inside | (d_src <= 0) | (ref_depth <= 0)
    pixel_error[bad] = np.inf
    depth_error[bad] = np.inf
    return {"u_src": u_src, "v_src": v_src, "z_src": z_src, "src_depth_at": d_src,
            "pixel_error": pixel_error, "depth_error": depth_error}


def warp_image(src_image: np.ndarray, u_src: np.ndarray, v_src: np.ndarray):
    """Bilinearly sample ``src_image [H, W, C]`` at ``(u_src, v_src)``; returns ``(values, inside)``."""
    return _bilinear(np.asarray(src_image, np.float64), u_src, v_src)


def point_visibility(points: np.ndarray, depths: np.ndarray, intrinsics: np.ndarray,
                     extrinsics: np.ndarray, rel_tol: float = 0.01) -> np.ndarray:
    """Which views see which points: bool ``[V, P]``.

    A point is visible in a view if it projects inside the image in front of the camera and its
    depth agrees with the view's depth map (``depths [V, H, W]``, 0 = no surface) at the nearest
    pixel within ``rel_tol`` (relative).
    """
    vis = np.zeros((len(depths), len(points)), dtype=bool)
    h, w = depths.shape[1:]
    for i in range(len(depths)):
        u, v, z = project(points, intrinsics[i], extrinsics[i])
        ui, vi = np.round(u), np.round(v)
        inside = (z > 0) & (ui >= 0) & (vi >= 0) & (ui <= w - 1) & (vi <= h - 1)
        ui = np.where(inside, ui, 0).astype(np.int64)
        vi = np.where(inside, vi, 0).astype(np.int64)
        d = depths[i][vi, ui]
        vis[i] = inside & (d > 0) & (np.abs(d - z) <= rel_tol * z)
    return vis


def view_selection_scores(points: np.ndarray, visibility: np.ndarray, centers: np.ndarray,
                          theta0: float = THETA0, sigma1: float = SIGMA1,
                          sigma2: float = SIGMA2) -> np.ndarray:
    """MVSNet's pairwise view-selection score (``colmap2mvsnet.py``), vectorised.

    ``score(i, j) = sum over points p seen by both i and j of G(theta_ij(p))`` with ``theta`` the
    angle in degrees between ``c_i - p`` and ``c_j - p`` and
    ``G(theta) = exp(-(theta - theta0)^2 / (2 sigma^2))``, ``sigma = sigma1`` if
    ``theta <= theta0`` else ``sigma2``.

    Args:
      points: ``[P, 3]`` world points; visibility: bool ``[V, P]``; centers: ``[V, 3]``.
    Returns:
      float64 ``[V, V]``, symmetric, zero diagonal.
    """
    points = np.asarray(points, np.float64)
    rays = np.asarray(centers, np.float64)[:, None, :] - points[None]  # [V, P, 3]
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    vis = np.asarray(visibility, bool)
    num_views = len(rays)
    scores = np.zeros((num_views, num_views))
    for i in range(num_views):
        cos = np.clip(np.einsum("pk,jpk->jp", rays[i], rays), -1.0, 1.0)  # [V, P]
        theta = np.degrees(np.arccos(cos))
        sigma = np.where(theta <= theta0, sigma1, sigma2)
        g = np.exp(-((theta - theta0) ** 2) / (2.0 * sigma ** 2))
        scores[i] = np.sum(g * (vis[i][None] & vis), axis=1)
    np.fill_diagonal(scores, 0.0)
    return scores


def select_views(scores: np.ndarray, num_src: int = 10,
                 centers: np.ndarray | None = None) -> list[tuple[int, list[int], list[float]]]:
    """Per reference view, the ``num_src`` best source views by score (MVSNet keeps 10).

    Returns ``pair.txt`` entries ``[(ref, [src...], [score...]), ...]``; a view never selects
    itself. Ties (above all views that share no sparse point with the reference, score 0) are
    broken by the distance between the camera ``centers [V, 3]`` when given, nearest first
    (MVSNet's ``colmap2mvsnet`` leaves their order to the sort), then by the lower view id.
    """
    num_views = len(scores)
    k = min(num_src, num_views - 1)
    ids = np.arange(num_views)
    pairs = []
    for i in range(num_views):
        distance = (np.zeros(num_views) if centers is None
                    else np.linalg.norm(np.asarray(centers) - np.asarray(centers)[i], axis=-1))
        order = [j for j in np.lexsort((ids, distance, -scores[i])) if j != i][:k]
        pairs.append((i, [int(j) for j in order], [float(scores[i, j]) for j in order]))
    return pairs
