"""Image renderer for the simulated tank: exact perspective, lens distortion,
anti-aliased tags, and an underwater look.

Geometry is exact by construction: every pixel is traced backwards. Its
distorted pixel coordinates are undistorted (once per camera, cached) into a
ray in the camera frame, the ray is intersected with each surface, and the
surface's texture is sampled there. Pixel (u, v) covers [u-0.5, u+0.5] x
[v-0.5, v+0.5] (OpenCV: the centre of the top-left pixel is (0, 0)).

Tags are anti-aliased by area: each sample is a small box in the tag's module
grid (the pixel's footprint, from the local Jacobian), and the box's exact
overlap with the black and white modules is its value. Pixels whose footprint
straddles a module edge are split into ``supersample`` x ``supersample``
sub-pixels, each a box of its own, so the edges of the rendered black square
sit where the projected true corners say, to a few thousandths of a pixel
(tests/test_sim.py measures it against polygon areas).

Occlusion: one depth buffer (camera z) across the tank, panels and tags.

The underwater look (``RenderOptions``): per-channel absorption and
backscatter growing with the distance along the ray,
``I = J exp(-beta d) + B (1 - exp(-beta d))``, a blue-green colour cast,
vignetting, Gaussian blur, shot and read noise, drifting particles and
optional JPEG compression. ``RenderOptions.clean()`` keeps only the geometry
and the colours, for accuracy tests.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from tagdock.camera import CameraModel
from tagdock.detect import DICTIONARIES
from tagdock.errors import SimError
from tagdock.geometry import invert
from tagdock.sim.scenes import Scene

#: Reflectances of the printed tag (the ink is not perfectly black).
TAG_BLACK = 0.06
TAG_WHITE = 0.88


@dataclass(frozen=True)
class RenderOptions:
    """How an image looks. Distances in metres, noise in 8-bit levels."""

    supersample: int = 3  # sub-pixels per axis on edge pixels of tags (clean(): 4)
    absorption_bgr: tuple[float, float, float] = (0.09, 0.07, 0.40)  # beta, 1/m
    backscatter_bgr: tuple[float, float, float] = (0.46, 0.40, 0.13)  # B, veiling light
    haze: float = 1.0  # scales absorption and backscatter (0: clear water)
    cast_bgr: tuple[float, float, float] = (1.0, 0.93, 0.72)  # light colour on surfaces
    exposure: float = 1.0
    vignetting: float = 0.35  # fractional darkening at the image corners
    blur_sigma: float = 0.7  # Gaussian blur, pixels (0: none)
    read_noise: float = 2.0  # standard deviation, 8-bit levels
    shot_noise: float = 0.6  # variance per level of signal
    particles: int = 30  # marine snow specks per frame at 1280x720 (scaled by image area)
    jpeg_quality: int | None = None  # compress and decode in memory (1..100)

    def __post_init__(self) -> None:
        if not isinstance(self.supersample, int) or not 1 <= self.supersample <= 16:
            raise SimError(f"supersample must be an integer in 1..16, got {self.supersample!r}")
        numbers = (
            self.haze,
            self.exposure,
            self.vignetting,
            self.blur_sigma,
            self.read_noise,
            self.shot_noise,
        )
        if not all(math.isfinite(x) and x >= 0 for x in numbers):
            raise SimError("render options must be finite and non-negative")
        if self.jpeg_quality is not None and not 1 <= self.jpeg_quality <= 100:
            raise SimError(f"jpeg_quality must be 1..100, got {self.jpeg_quality!r}")

    @classmethod
    def clean(cls, **changes) -> RenderOptions:
        """Geometry only: no haze, vignetting, blur, noise, particles or JPEG."""
        base = cls(
            supersample=4,
            haze=0.0,
            vignetting=0.0,
            blur_sigma=0.0,
            read_noise=0.0,
            shot_noise=0.0,
            particles=0,
            jpeg_quality=None,
        )
        return replace(base, **changes)


# --------------------------------------------------------------------------- textures


@functools.lru_cache(maxsize=1024)
def tag_bits(tag_id: int, family: str = "tag36h11", border_bits: int = 1) -> np.ndarray:
    """The tag's module grid in the reference orientation (row 0 at the top as
    printed), 1 = white, 0 = black, black border included, no white margin:
    shape (n, n) with n = data bits + 2 * border_bits. OpenCV draws APRILTAG
    markers rotated 180 degrees from the reference images, hence the rot90."""
    if family not in DICTIONARIES:
        raise SimError(f"unknown tag family {family!r}")
    dictionary = cv2.aruco.getPredefinedDictionary(DICTIONARIES[family])
    if not 0 <= tag_id < dictionary.bytesList.shape[0]:
        count = dictionary.bytesList.shape[0]
        raise SimError(f"tag id {tag_id} is not in {family} (0..{count - 1})")
    n = dictionary.markerSize + 2 * border_bits
    marker = cv2.aruco.generateImageMarker(dictionary, tag_id, n, borderBits=border_bits)
    bits = np.rot90(marker, 2) > 127
    bits.setflags(write=False)
    return bits


def tag_texture(tag_id: int, family: str = "tag36h11", margin: int = 1) -> np.ndarray:
    """uint8 image of the tag, one pixel per module, with ``margin`` white modules
    round it (margin 1 equals the reference PNGs)."""
    bits = tag_bits(tag_id, family)
    return np.pad(bits.astype(np.uint8) * 255, margin, constant_values=255)


@functools.lru_cache(maxsize=256)
def _tag_grid(tag_id: int, family: str, margin_cells: int) -> np.ndarray:
    """(2, n+2, n+2) float32: premultiplied white and coverage of the tag's
    module grid (with its white margin), in a ring of empty cells."""
    bits = tag_bits(tag_id, family).astype(np.float32)
    white = np.pad(bits, margin_cells, constant_values=1.0)
    alpha = np.ones_like(white)
    grid = np.stack([np.pad(white, 1), np.pad(alpha, 1)])
    grid.setflags(write=False)
    return grid


@functools.lru_cache(maxsize=8)
def _grain(seed: int = 2024) -> np.ndarray:
    """A 256x256 tileable grain texture in about [-1, 1] for tank surfaces."""
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    fine = gaussian_filter(rng.standard_normal((256, 256)), 0.8, mode="wrap")
    coarse = gaussian_filter(rng.standard_normal((256, 256)), 9.0, mode="wrap")
    fine, coarse = fine / fine.std(), coarse / coarse.std()
    out = (0.35 * fine + 0.65 * coarse).astype(np.float32)
    out.setflags(write=False)
    return out


# --------------------------------------------------------------------------- rays


@dataclass(frozen=True, eq=False)
class RayGrid:
    """Per-pixel rays of one camera: normalized undistorted coordinates of the
    pixel centres (H, W, 2) float64; the same at the background's coarser
    resolution (``coarse`` pixels of ``factor`` x ``factor``), with ray lengths
    |(x, y, 1)| and the radial vignetting term r^2 (0 at the principal point,
    1 at the image corner)."""

    normalized: np.ndarray
    factor: int
    coarse: np.ndarray
    coarse_length: np.ndarray
    coarse_falloff: np.ndarray
    coarse_x: np.ndarray
    coarse_y: np.ndarray
    fov_lo: np.ndarray  # bounds of the normalized coordinates seen, a little widened
    fov_hi: np.ndarray


def _radtan_pixels(camera: CameraModel, x: np.ndarray, y: np.ndarray):
    """OpenCV's rational radial-tangential model (4, 5 or 8 coefficients) in
    numpy: pixels (u, v) of normalized coordinates (x, y)."""
    k = list(camera.distortion) + [0.0] * (8 - len(camera.distortion))
    k1, k2, p1, p2, k3, k4, k5, k6 = k
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return camera.fx * xd + camera.cx, camera.fy * yd + camera.cy


def undistort_grid(camera: CameraModel, pixels: np.ndarray) -> np.ndarray:
    """Normalized coordinates (N, 2) of distorted pixels (N, 2), converged by
    Newton steps on the forward model until the reprojection error is below
    1e-9 px (OpenCV's iteration alone stops short of that), then checked on a
    sample against OpenCV's own projection."""
    uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
    target = uv.reshape(-1, 2)
    if camera.model == "fisheye":
        xy = cv2.fisheye.undistortPoints(uv, camera.K, camera.dist).reshape(-1, 2)
        forward = camera.distort_normalized
    else:
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-12)
        xy = cv2.undistortPoints(
            uv, camera.K, camera.dist, R=np.eye(3), P=np.eye(3), criteria=criteria
        ).reshape(-1, 2)

        def forward(p: np.ndarray) -> np.ndarray:
            return np.column_stack(_radtan_pixels(camera, p[:, 0], p[:, 1]))

    eps = 1e-7
    for _ in range(8):
        f = forward(xy)
        err = f - target
        if np.abs(err).max() < 1e-9:
            break
        fx = forward(xy + np.array([eps, 0.0]))
        fy = forward(xy + np.array([0.0, eps]))
        j11, j21 = (fx - f).T / eps
        j12, j22 = (fy - f).T / eps
        det = j11 * j22 - j12 * j21
        dx = (j22 * err[:, 0] - j12 * err[:, 1]) / det
        dy = (-j21 * err[:, 0] + j11 * err[:, 1]) / det
        xy = xy - np.column_stack([dx, dy])
    step = max(1, len(xy) // 4000)  # OpenCV's projection is slow: check a sample
    sample = slice(0, None, step)
    # (contiguous: cv2.fisheye.distortPoints misreads strided arrays)
    checked = camera.distort_normalized(np.ascontiguousarray(xy[sample]))
    residual = np.abs(checked - target[sample]).max()
    if not residual < 1e-6:
        raise SimError(f"lens model does not invert over the image (residual {residual:.2g} px)")
    return xy


@functools.lru_cache(maxsize=6)
def ray_grid(camera: CameraModel) -> RayGrid:
    """The camera's :class:`RayGrid` (computed once per camera, then cached)."""
    w, h = camera.width, camera.height
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    pixels = np.stack([u, v], axis=-1).reshape(-1, 2)
    normalized = undistort_grid(camera, pixels).reshape(h, w, 2)
    factor = 2 if min(w, h) >= 64 else 1
    size = (max(1, w // factor), max(1, h // factor))
    coarse = cv2.resize(normalized, size, interpolation=cv2.INTER_AREA).astype(np.float32)
    coarse = coarse.reshape(size[1], size[0], 2)
    length = np.sqrt(1.0 + (coarse**2).sum(axis=2)).astype(np.float32)
    cu = (np.arange(size[0]) + 0.5) * w / size[0] - 0.5
    cv_ = (np.arange(size[1]) + 0.5) * h / size[1] - 0.5
    r2 = ((cu[None, :] - camera.cx) ** 2 + (cv_[:, None] - camera.cy) ** 2) / (
        max(camera.cx, w - 1 - camera.cx) ** 2 + max(camera.cy, h - 1 - camera.cy) ** 2
    )
    lo, hi = normalized.reshape(-1, 2).min(axis=0), normalized.reshape(-1, 2).max(axis=0)
    widen = 0.02 * (hi - lo)
    grid = RayGrid(
        normalized,
        factor,
        coarse,
        length,
        r2.astype(np.float32),
        np.ascontiguousarray(coarse[..., 0]),
        np.ascontiguousarray(coarse[..., 1]),
        lo - widen,
        hi + widen,
    )
    for a in (
        grid.normalized,
        grid.coarse,
        grid.coarse_length,
        grid.coarse_falloff,
    ):
        a.setflags(write=False)
    return grid


# --------------------------------------------------------------------------- rendering


def render(
    scene: Scene,
    camera: CameraModel,
    map_T_camera: np.ndarray,
    rng: np.random.Generator | None = None,
    options: RenderOptions | None = None,
) -> np.ndarray:
    """A BGR uint8 image (camera.height, camera.width, 3) of ``scene`` seen by
    ``camera`` at ``map_T_camera``. ``rng`` drives noise and particles (None: a
    fixed seed, so the image is reproducible)."""
    options = options or RenderOptions()
    rng = rng if rng is not None else np.random.default_rng(0)
    map_T_camera = np.asarray(map_T_camera, dtype=float)
    if map_T_camera.shape != (4, 4) or not np.all(np.isfinite(map_T_camera)):
        raise SimError("map_T_camera must be a finite 4x4 transform")
    rays = ray_grid(camera)
    camera_T_map = invert(map_T_camera)
    coarse_radiance, coarse_depth = _background(scene, rays, map_T_camera)
    _draw_panels(scene.panels, rays, camera_T_map, coarse_radiance, coarse_depth)
    water = _water(coarse_depth, rays, options)
    coarse_image = cv2.add(cv2.multiply(coarse_radiance, water.gain), water.veil)
    image = cv2.resize(coarse_image, (camera.width, camera.height), interpolation=cv2.INTER_LINEAR)
    # Tags are inside the (convex) tank, so nothing of the tank can hide them:
    # the depth buffer holds tags only, panels are tested exactly per tag.
    depth = np.full((camera.height, camera.width), np.inf)
    tags = sorted(
        scene.tag_map.tags.values(),
        key=lambda t: -float((camera_T_map @ t.map_T_tag)[2, 3]),
    )
    margin = scene.tag_margin_modules
    for tag in tags:
        _draw_tag(
            scene.panels,
            tag,
            scene.tag_map.family,
            margin,
            camera,
            rays,
            camera_T_map,
            image,
            depth,
            water,
            options.supersample,
        )
    return _finish(image, options, rng)


_FACE_COLOURS = np.array(
    [
        [0.74, 0.72, 0.64],  # walls x = lo, x = hi
        [0.74, 0.72, 0.64],
        [0.70, 0.70, 0.66],  # walls y = lo, y = hi
        [0.70, 0.70, 0.66],
        [0.58, 0.62, 0.60],  # floor
        [0.95, 0.93, 0.86],  # water surface, seen from below
    ],
    dtype=np.float32,
)


def _background(
    scene: Scene, rays: RayGrid, map_T_camera: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Radiance (h, w, 3) float32 of the tank's walls (0.25 m tiles with grout
    and grain), floor and water surface at the coarse resolution, and the
    camera-z depth (h, w) of those hits. The camera must be inside the tank."""
    R = map_T_camera[:3, :3].astype(np.float32)
    c = map_T_camera[:3, 3]
    x, y = rays.coarse_x, rays.coarse_y
    d = [R[k, 0] * x + R[k, 1] * y + R[k, 2] for k in range(3)]
    lo, hi = scene.tank.lo, scene.tank.hi
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ts = []
        for k in range(3):
            inv = np.float32(1.0) / d[k]
            # inside the box hi - c > 0 > lo - c: the exit is the positive one
            ts.append(np.maximum(np.float32(hi[k] - c[k]) * inv, np.float32(lo[k] - c[k]) * inv))
    depth = np.minimum(np.minimum(ts[0], ts[1]), ts[2])
    on_x = ts[0] == depth
    on_z = (ts[2] == depth) & ~on_x
    on_y = ~on_x & ~on_z
    face = np.where(on_x, d[0] > 0, np.where(on_y, 2 + (d[1] > 0), 4 + (d[2] > 0)))
    face = face.astype(np.intp)
    depth = np.minimum(depth, np.float32(1e4))
    p0 = np.float32(c[0]) + depth * d[0]
    p1 = np.float32(c[1]) + depth * d[1]
    s = np.where(on_x, p1, p0) * np.float32(4.0)  # in 0.25 m tiles
    t = np.where(on_z, p1, np.float32(c[2]) + depth * d[2]) * np.float32(4.0)
    fs = np.abs(s - np.round(s))
    ft = np.abs(t - np.round(t))
    grout = (np.minimum(fs, ft) < np.float32(0.024)).astype(np.float32)
    grain = _grain()
    gi = ((s * np.float32(20.0)).astype(np.int32) + 97 * face) & 255
    gj = (t * np.float32(20.0)).astype(np.int32) & 255
    tile = (s.astype(np.int32) * 7 + t.astype(np.int32) * 13 + 31 * face) & 255
    shade = 1.0 + 0.07 * grain[gi, gj] + 0.04 * grain[tile, 17] - 0.3 * grout
    surface = face == 5
    if surface.any():
        ripple = 1.0 + 0.08 * np.sin(p0[surface] * 9.0 + 3.0 * np.sin(p1[surface] * 5.0))
        shade[surface] = ripple
    radiance = _FACE_COLOURS[face] * shade[..., None]
    return radiance, depth


def _bbox(
    camera: CameraModel,
    rays: RayGrid,
    camera_T_obj: np.ndarray,
    half_x: float,
    half_y: float,
    pad: int = 2,
) -> tuple[int, int, int, int] | None:
    """Pixel box (u0, v0, u1, v1) holding the distorted image of the rectangle
    |x| <= half_x, |y| <= half_y of an object's z = 0 plane, or None if unseen.

    The rectangle is clipped to z >= 1 cm in front of the camera and bounded in
    normalized coordinates (exact, no distortion), then that bound, cut to the
    camera's field of view, is distorted into pixels."""
    k = np.linspace(-1.0, 1.0, 9)
    ring = np.concatenate(
        [
            np.column_stack([k * half_x, np.full(9, half_y)]),
            np.column_stack([np.full(9, half_x), -k * half_y]),
            np.column_stack([-k * half_x, np.full(9, -half_y)]),
            np.column_stack([np.full(9, -half_x), k * half_y]),
        ]
    )
    pts = ring @ camera_T_obj[:3, :2].T + camera_T_obj[:3, 3]
    near = 0.01
    z = pts[:, 2]
    if np.all(z < near):
        return None
    if np.any(z < near):  # clip the closed polygon against the plane z = near
        clipped = []
        for p0, p1 in zip(pts, np.roll(pts, -1, axis=0), strict=True):
            if p0[2] >= near:
                clipped.append(p0)
            if (p0[2] >= near) != (p1[2] >= near):
                f = (near - p0[2]) / (p1[2] - p0[2])
                clipped.append(p0 + f * (p1 - p0))
        pts = np.array(clipped)
    xy = pts[:, :2] / pts[:, 2:3]
    fov_lo, fov_hi = rays.fov_lo, rays.fov_hi
    lo = np.maximum(xy.min(axis=0), fov_lo)
    hi = np.minimum(xy.max(axis=0), fov_hi)
    if np.any(lo > hi):
        return None
    if np.all(z >= near) and np.all(xy >= fov_lo) and np.all(xy <= fov_hi):
        px = camera.distort_normalized(xy)
    else:
        k = np.linspace(0.0, 1.0, 9)
        box = np.concatenate(
            [
                np.column_stack([lo[0] + k * (hi[0] - lo[0]), np.full(9, lo[1])]),
                np.column_stack([lo[0] + k * (hi[0] - lo[0]), np.full(9, hi[1])]),
                np.column_stack([np.full(9, lo[0]), lo[1] + k * (hi[1] - lo[1])]),
                np.column_stack([np.full(9, hi[0]), lo[1] + k * (hi[1] - lo[1])]),
            ]
        )
        px = camera.distort_normalized(box)
    u0 = max(math.floor(px[:, 0].min()) - pad, 0)
    v0 = max(math.floor(px[:, 1].min()) - pad, 0)
    u1 = min(math.ceil(px[:, 0].max()) + pad + 1, camera.width)
    v1 = min(math.ceil(px[:, 1].max()) + pad + 1, camera.height)
    if u1 - u0 < 1 or v1 - v0 < 1:
        return None
    return u0, v0, u1, v1


def _may_see(centre: np.ndarray, radius: float, rays: RayGrid) -> bool:
    """False when a sphere (camera frame) is surely outside the field of view."""
    z = centre[2]
    if z < -radius:
        return False
    if z <= radius:
        return True
    slack = radius / (z - radius)
    xy = centre[:2] / z
    return bool(np.all(xy + slack >= rays.fov_lo) and np.all(xy - slack <= rays.fov_hi))


def _plane_hits(obj_T_camera: np.ndarray, normalized: np.ndarray):
    """Intersections of camera rays (normalized coordinates, (..., 2)) with an
    object's z = 0 plane: object-frame x, y, and camera-z depth t (inf if the
    ray misses)."""
    R = obj_T_camera[:3, :3]
    o = obj_T_camera[:3, 3]
    x, y = normalized[..., 0], normalized[..., 1]
    dz = R[2, 0] * x + R[2, 1] * y + R[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[2] / dz
    t = np.where(np.isfinite(t) & (t > 0), t, np.inf)
    tt = np.where(np.isfinite(t), t, 0.0)
    px = o[0] + tt * (R[0, 0] * x + R[0, 1] * y + R[0, 2])
    py = o[1] + tt * (R[1, 0] * x + R[1, 1] * y + R[1, 2])
    return px, py, t


def _draw_panels(
    panels, rays: RayGrid, camera_T_map: np.ndarray, radiance: np.ndarray, depth: np.ndarray
) -> None:
    """Paint the panels (e.g. a docking plate) into the coarse background."""
    grain = _grain()
    for panel in panels:
        panel_T_camera = invert(camera_T_map @ panel.map_T_panel)
        if panel_T_camera[2, 3] <= 0:  # seen from behind
            continue
        px, py, t = _plane_hits(panel_T_camera, rays.coarse)
        hit = (np.abs(px) <= panel.width / 2) & (np.abs(py) <= panel.height / 2) & (t < depth)
        if not hit.any():
            continue
        gi = (px[hit] * 150).astype(np.int32) & 255
        gj = (py[hit] * 150).astype(np.int32) & 255
        shade = 1.0 + 0.05 * grain[gi, gj]
        radiance[hit] = np.array(panel.colour_bgr, dtype=np.float32) * shade[:, None]
        depth[hit] = t[hit]


def _panel_depth(panels, camera_T_map: np.ndarray, normalized: np.ndarray) -> np.ndarray:
    """Camera-z depth of the nearest panel along each ray (inf where none)."""
    nearest = np.full(normalized.shape[:2], np.inf)
    for panel in panels:
        panel_T_camera = invert(camera_T_map @ panel.map_T_panel)
        px, py, t = _plane_hits(panel_T_camera, normalized)
        inside = (np.abs(px) <= panel.width / 2) & (np.abs(py) <= panel.height / 2)
        nearest = np.where(inside & (t < nearest), t, nearest)
    return nearest


def _box_lookup(grid: np.ndarray, a: np.ndarray, b: np.ndarray, ha: np.ndarray, hb: np.ndarray):
    """Exact mean of ``grid`` (2, n+2, n+2) over the axis-aligned boxes centred
    at module coordinates (a, b) (column, row of the unpadded grid) with half
    widths (ha, hb) < 0.5 module. Returns (white, alpha), premultiplied."""
    size = grid.shape[1]
    ha = np.clip(ha, 1e-6, 0.4999)
    hb = np.clip(hb, 1e-6, 0.4999)
    a = a + 1.0
    b = b + 1.0
    a0 = np.floor(a - ha)
    b0 = np.floor(b - hb)
    wa = np.clip((a + ha - (a0 + 1.0)) / (2.0 * ha), 0.0, 1.0)
    wb = np.clip((b + hb - (b0 + 1.0)) / (2.0 * hb), 0.0, 1.0)
    c0 = np.clip(a0, 0, size - 2).astype(np.intp)
    r0 = np.clip(b0, 0, size - 2).astype(np.intp)
    # boxes entirely left/above the grid land on the empty ring: all weight on c0/r0
    wa = np.where(a0 < 0, 0.0, np.where(a0 > size - 2, 1.0, wa))
    wb = np.where(b0 < 0, 0.0, np.where(b0 > size - 2, 1.0, wb))
    flat = r0 * size + c0
    out = []
    for channel in grid.reshape(2, -1):
        top = channel.take(flat) * (1 - wa) + channel.take(flat + 1) * wa
        bottom = channel.take(flat + size) * (1 - wa) + channel.take(flat + size + 1) * wa
        out.append(top * (1 - wb) + bottom * wb)
    return out[0], out[1]


def _draw_tag(
    panels,
    tag,
    family: str,
    margin_modules: float,
    camera: CameraModel,
    rays: RayGrid,
    camera_T_map: np.ndarray,
    image: np.ndarray,
    depth: np.ndarray,
    water: Water,
    supersample: int,
) -> None:
    camera_T_tag = camera_T_map @ tag.map_T_tag
    tag_T_camera = invert(camera_T_tag)
    if tag_T_camera[2, 3] <= 1e-6:  # camera behind the tag's face
        return
    bits = tag_bits(tag.id, family)
    n_black = bits.shape[0]
    module = tag.size / n_black
    margin_cells = max(1, math.ceil(margin_modules))
    half = tag.size / 2 + margin_cells * module
    if not _may_see(camera_T_tag[:3, 3], math.sqrt(2.0) * half, rays):
        return
    box = _bbox(camera, rays, camera_T_tag, half, half)
    if box is None:
        return
    u0, v0, u1, v1 = box
    grid = _tag_grid(tag.id, family, margin_cells)
    n_norm = rays.normalized[v0:v1, u0:u1]
    x, y, t = _plane_hits(tag_T_camera, n_norm)
    a = ((x + half) / module).astype(np.float32)
    b = ((half - y) / module).astype(np.float32)
    if a.shape[0] >= 2 and a.shape[1] >= 2:
        a_u, a_v = np.gradient(a, axis=1), np.gradient(a, axis=0)
        b_u, b_v = np.gradient(b, axis=1), np.gradient(b, axis=0)
    else:
        a_u = a_v = b_u = b_v = np.full(a.shape, 1e-3)
    ext_a = np.abs(a_u) + np.abs(a_v)  # footprint extent of one pixel, in modules
    ext_b = np.abs(b_u) + np.abs(b_v)
    finite = np.isfinite(t) & np.isfinite(ext_a) & np.isfinite(ext_b)
    occluder = depth[v0:v1, u0:u1]
    if panels:
        occluder = np.minimum(occluder, _panel_depth(panels, camera_T_map, n_norm))
    visible = finite & (t < occluder)
    if not visible.any():
        return
    # Decide per pixel with a slightly enlarged footprint: uniform pixels take
    # their one cell's value, pixels on an edge get sub-pixel boxes.
    guard = 0.6
    wide_w, wide_a = _box_lookup(grid, a, b, guard * ext_a, guard * ext_b)
    tol = 1e-6
    full = wide_a > 1.0 - tol
    uniform = ((wide_a < tol) | full) & ((wide_w < tol) | (np.abs(wide_w - wide_a) < tol))
    uniform &= (guard * ext_a < 0.4999) & (guard * ext_b < 0.4999)
    uniform |= ~visible
    white = np.where(visible, np.round(wide_w), 0.0)
    alpha = np.where(visible, np.round(wide_a), 0.0)
    edge = ~uniform & (ext_a < supersample) & (ext_b < supersample)
    blurry = ~uniform & ~edge  # a module smaller than a pixel: one wide box
    if blurry.any():
        bw, ba = _box_lookup(
            grid,
            a[blurry],
            b[blurry],
            0.4999 * np.ones(blurry.sum()),
            0.4999 * np.ones(blurry.sum()),
        )
        white[blurry], alpha[blurry] = bw, ba
    if edge.any():
        ev, eu = np.nonzero(edge)
        white[ev, eu], alpha[ev, eu] = _supersample_tag(
            grid,
            a[ev, eu],
            b[ev, eu],
            (a_u[ev, eu], a_v[ev, eu], b_u[ev, eu], b_v[ev, eu]),
            supersample,
        )
    alpha = alpha.astype(np.float32)
    grey = (TAG_BLACK * alpha + (TAG_WHITE - TAG_BLACK) * white).astype(np.float32)
    gain, veil = water.patch(box)
    region = image[v0:v1, u0:u1]
    covered = alpha > 0
    a = alpha[covered][:, None]
    region[covered] = (
        region[covered] * (1.0 - a) + grey[covered][:, None] * gain[covered] + a * veil[covered]
    )
    depth[v0:v1, u0:u1] = np.where(alpha > 0.5, t, depth[v0:v1, u0:u1])


def _supersample_tag(
    grid: np.ndarray, a: np.ndarray, b: np.ndarray, jac: tuple, supersample: int
) -> tuple[np.ndarray, np.ndarray]:
    """Mean (white, alpha) over ``supersample``^2 sub-pixel boxes of pixels whose
    centres are at module coordinates (a, b) with Jacobian ``jac`` = (da/du,
    da/dv, db/du, db/dv). Within a pixel the map from image to tag plane is
    taken as affine (its curvature moves a sub-pixel by < 1e-4 px here)."""
    k = (np.arange(supersample) + 0.5) / supersample - 0.5
    du, dv = np.meshgrid(k, k)
    du, dv = du.reshape(1, -1), dv.reshape(1, -1)
    a_u, a_v, b_u, b_v = (j[:, None] for j in jac)
    sa = a[:, None] + a_u * du + a_v * dv
    sb = b[:, None] + b_u * du + b_v * dv
    scale = 0.5 / supersample
    ha = np.broadcast_to(scale * (np.abs(a_u) + np.abs(a_v)), sa.shape)
    hb = np.broadcast_to(scale * (np.abs(b_u) + np.abs(b_v)), sb.shape)
    white, alpha = _box_lookup(grid, sa, sb, ha, hb)
    return white.mean(axis=1), alpha.mean(axis=1)


@dataclass(frozen=True, eq=False)
class Water:
    """What lies between a surface and the sensor, per coarse pixel (h, w, 3),
    in 8-bit levels: an image is ``radiance * gain + veil`` (light colour,
    exposure, absorption and backscatter along the ray, vignetting)."""

    gain: np.ndarray
    veil: np.ndarray
    factor: int
    shape: tuple[int, int]  # full-resolution (height, width)

    def patch(self, box: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
        """(gain, veil) at full resolution over the pixel box (u0, v0, u1, v1),
        interpolated as the full-image resize would."""
        u0, v0, u1, v1 = box
        f = self.factor
        if f == 1:
            return self.gain[v0:v1, u0:u1], self.veil[v0:v1, u0:u1]
        hc, wc = self.gain.shape[:2]
        j0, j1 = max(v0 // f - 1, 0), min((v1 - 1) // f + 2, hc)
        i0, i1 = max(u0 // f - 1, 0), min((u1 - 1) // f + 2, wc)
        out = []
        for coarse in (self.gain, self.veil):
            up = cv2.resize(
                coarse[j0:j1, i0:i1], ((i1 - i0) * f, (j1 - j0) * f), interpolation=cv2.INTER_LINEAR
            )
            need_v, need_u = v1 - j0 * f, u1 - i0 * f
            if up.shape[0] < need_v or up.shape[1] < need_u:  # odd image sizes
                up = cv2.copyMakeBorder(
                    up,
                    0,
                    max(0, need_v - up.shape[0]),
                    0,
                    max(0, need_u - up.shape[1]),
                    cv2.BORDER_REPLICATE,
                )
            out.append(up[v0 - j0 * f : need_v, u0 - i0 * f : need_u])
        return out[0], out[1]


def _water(depth: np.ndarray, rays: RayGrid, options: RenderOptions) -> Water:
    """The :class:`Water` of a frame from the coarse depth of the tank."""
    scale = np.float32(255.0 * options.exposure)
    vignette = (1.0 - np.float32(options.vignetting) * rays.coarse_falloff)[..., None]
    cast = np.array(options.cast_bgr, dtype=np.float32)
    if options.haze > 0:
        distance = (np.minimum(depth, np.float32(50.0)) * rays.coarse_length)[..., None]
        beta = np.array(options.absorption_bgr, dtype=np.float32) * np.float32(options.haze)
        transmission = np.exp(-distance * beta)
        veil = np.array(options.backscatter_bgr, dtype=np.float32) * (1.0 - transmission)
        gain = cast * transmission
    else:
        gain = np.broadcast_to(cast, (*depth.shape, 3))
        veil = np.zeros((*depth.shape, 3), dtype=np.float32)
    gain = np.ascontiguousarray(gain * vignette * scale, dtype=np.float32)
    veil = np.ascontiguousarray(veil * vignette * scale, dtype=np.float32)
    full = (rays.normalized.shape[0], rays.normalized.shape[1])
    return Water(gain, veil, rays.factor, full)


def _finish(image: np.ndarray, options: RenderOptions, rng: np.random.Generator) -> np.ndarray:
    """Optics and sensor: the image in 8-bit levels (H, W, 3) float32 → BGR uint8."""
    if options.particles > 0:
        image = _particles(image, rng, options.particles)
    if options.blur_sigma > 0:
        image = cv2.GaussianBlur(image, (0, 0), options.blur_sigma)
    out = np.clip(image + np.float32(0.5), 0, 255).astype(np.uint8)
    if options.read_noise > 0 or options.shot_noise > 0:
        levels = np.arange(256, dtype=np.float32)
        sigma_of = np.sqrt(
            np.float32(options.read_noise**2) + np.float32(options.shot_noise) * levels
        )
        sigma = sigma_of[out[..., 1]]
        noise = sigma * rng.standard_normal(sigma.shape, dtype=np.float32)
        out = cv2.add(out, cv2.merge([noise, noise, noise]), dtype=cv2.CV_8U)
    if options.jpeg_quality is not None:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, options.jpeg_quality])
        if not ok:
            raise SimError("JPEG encoding failed")
        out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return out


def _particles(image: np.ndarray, rng: np.random.Generator, count: int) -> np.ndarray:
    """Marine snow: small soft bright Gaussian specks at random places, added
    in place; ``count`` and their size are for a 1280x720 image and scale with it."""
    h, w = image.shape[:2]
    scale = w / 1280.0
    n = int(rng.poisson(count * (w * h) / (1280.0 * 720.0)))
    for _ in range(n):
        u, v = rng.uniform(0, w), rng.uniform(0, h)
        sigma = max(0.4, rng.uniform(0.4, 1.3) * scale)
        level = np.float32(rng.uniform(25.0, 90.0))
        r = math.ceil(3 * sigma)
        u0, u1 = max(int(u) - r, 0), min(int(u) + r + 1, w)
        v0, v1 = max(int(v) - r, 0), min(int(v) + r + 1, h)
        gu = np.exp(-0.5 * ((np.arange(u0, u1) - u) / sigma) ** 2).astype(np.float32)
        gv = np.exp(-0.5 * ((np.arange(v0, v1) - v) / sigma) ** 2).astype(np.float32)
        image[v0:v1, u0:u1] += (level * np.outer(gv, gu))[..., None]
    return image


# --------------------------------------------------------------------------- ground truth


def project_tag_corners(tag, camera: CameraModel, map_T_camera: np.ndarray) -> np.ndarray:
    """True pixel corners (4, 2) of ``tag`` in CONTRACT order."""
    camera_T_map = invert(np.asarray(map_T_camera, dtype=float))
    corners = tag.corners_map() @ camera_T_map[:3, :3].T + camera_T_map[:3, 3]
    return camera.project(corners)


def visible_tags(
    scene: Scene,
    camera: CameraModel,
    map_T_camera: np.ndarray,
    border_px: float = 2.0,
    min_side_px: float = 0.0,
    max_off_axis_deg: float = 90.0,
) -> list[int]:
    """Ids of tags whose four corners (and the white margin's) are in front of
    the camera and at least ``border_px`` inside the image, that face it within
    ``max_off_axis_deg``, and whose shortest side is at least ``min_side_px``.
    Occlusion is not checked: in the built-in scenes nothing hides a tag."""
    camera_T_map = invert(np.asarray(map_T_camera, dtype=float))
    out = []
    for tag_id in scene.tag_map.ids:
        tag = scene.tag_map[tag_id]
        camera_T_tag = camera_T_map @ tag.map_T_tag
        centre = camera_T_tag[:3, 3]
        normal = camera_T_tag[:3, 2]
        cos_off = float(-normal @ centre / np.linalg.norm(centre))
        if cos_off <= math.cos(math.radians(max_off_axis_deg)):
            continue
        module = tag.size / (tag_bits(tag_id, scene.tag_map.family).shape[0])
        h = tag.size / 2 + module
        obj = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=float)
        pts = obj @ camera_T_tag[:3, :3].T + camera_T_tag[:3, 3]
        if np.any(pts[:, 2] <= 0.05):
            continue
        px = camera.project(pts)
        if (
            (px.min(axis=0) < border_px).any()
            or px[:, 0].max() > camera.width - 1 - border_px
            or px[:, 1].max() > camera.height - 1 - border_px
        ):
            continue
        corners = project_tag_corners(tag, camera, map_T_camera)
        side = np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1).min()
        if side < min_side_px:
            continue
        out.append(tag_id)
    return out
