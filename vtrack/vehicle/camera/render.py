"""Render a camera image of the world from the true camera pose.

Everything in the world is planar: the ground (z = 0 in I), the ArUco markers lying on
it, the leader's top plate (z = −height) and the four sides of the leader's body.  A
plane with local metric coordinates (X, Y) at origin o and axes e1, e2 (in I) maps to
pixels by the homography

    p ~ A R_C_I [e1  e2  (o − x_IC)] [X, Y, 1]ᵀ          (eq. (18) applied to a plane)

so each textured plane is one ``cv2.warpPerspective`` from its texture: the geometry is
exact to OpenCV's 1/32 px interpolation grid.  Pixel and texel centres are at integer
coordinates (OpenCV's convention); texel (i, j) of a texture with texel size Δ covers
[iΔ, (i+1)Δ) × [jΔ, (j+1)Δ) of its plane.  Textures carry mip levels (box-filtered
halvings) and each plane is drawn from the level nearest one texel per pixel, so edges
are area-sampled rather than aliased and corners stay where the geometry puts them.

Painter's order: ground, markers, leader sides (those facing the camera), leader plate;
the sky, where the camera looks above the horizon, is a flat fill.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from vtrack.geometry.camera import Intrinsics
from vtrack.vehicle.world.ground import Marker, QUIET_ZONE_MODULES, modules
from vtrack.vehicle.world.leader import LeaderPattern, LeaderState

__all__ = ["Texture", "Scene", "render", "plane_homography", "NoiseBank"]

TEXELS_PER_MODULE = 32
PLATE_TEXELS = 1024
GROUND_TILE_TEXELS = 2048

# Colours (BGR, 0-255).
C_PLATE = (232, 232, 228)
C_BLACK = (22, 22, 24)
C_MARKER_WHITE = (226, 228, 230)
C_BODY = (92, 74, 58)
C_SKY = (220, 200, 180)


def _to_channels(color, channels):
    if channels == 3:
        return np.array(color, dtype=np.float32)
    b, g, r = color
    return np.array([0.114 * b + 0.587 * g + 0.299 * r], dtype=np.float32)


@dataclass
class Texture:
    """A texture with its mip levels: ``levels[L]`` has texels of size ``texel * 2**L`` m."""

    levels: list
    texel: float  # m per texel at level 0
    single: list | None = None  # ground tile only: one period per level (levels hold 2×2)

    @classmethod
    def from_image(cls, img: np.ndarray, texel: float, min_texels: int = 4) -> "Texture":
        levels = [np.ascontiguousarray(img)]
        while min(levels[-1].shape[:2]) >= 2 * min_texels and \
                levels[-1].shape[0] % 2 == 0 and levels[-1].shape[1] % 2 == 0:
            h, w = levels[-1].shape[:2]
            levels.append(cv2.resize(levels[-1], (w // 2, h // 2), interpolation=cv2.INTER_AREA))
        return cls(levels, texel)

    def level_for(self, texels_per_pixel: float) -> int:
        if not texels_per_pixel > 1.0:
            return 0
        return min(len(self.levels) - 1, int(math.floor(math.log2(texels_per_pixel))))

    def texel_to_plane(self, level: int) -> np.ndarray:
        """Texel-centre coordinates at ``level`` → plane-local metric (X, Y)."""
        d = self.texel * (1 << level)
        return np.array([[d, 0.0, 0.5 * d], [0.0, d, 0.5 * d], [0.0, 0.0, 1.0]])


def plane_homography(K: Intrinsics, x_IC_I, R_I_C, o, e1, e2) -> np.ndarray:
    """Plane-local (X, Y, 1) → homogeneous pixel, for the plane o + X e1 + Y e2 in I."""
    B = np.column_stack((e1, e2, np.asarray(o, dtype=float) - x_IC_I))
    return K.A @ (R_I_C.T @ B)


# --------------------------------------------------------------------------- textures


def _coverage_1d(n: int, lo: float, hi: float) -> np.ndarray:
    """Fraction of each texel [i, i+1) covered by [lo, hi) (texel units)."""
    i = np.arange(n, dtype=np.float64)
    return np.clip(np.minimum(i + 1, hi) - np.maximum(i, lo), 0.0, 1.0)


def _paint_rect(tex, x0, x1, y0, y1, color):
    """Paint an axis-aligned rectangle (texel units, any real bounds) with exact coverage."""
    cov = np.outer(_coverage_1d(tex.shape[0], y0, y1), _coverage_1d(tex.shape[1], x0, x1))
    cov = cov[..., None].astype(np.float32)
    tex *= 1.0 - cov
    tex += cov * color


def _paint_disc(tex, cx, cy, r, color, ss=8):
    """Paint a disc (texel units) with coverage estimated on an ss×ss subsample grid."""
    x0, x1 = int(math.floor(cx - r)), int(math.ceil(cx + r))
    y0, y1 = int(math.floor(cy - r)), int(math.ceil(cy + r))
    off = (np.arange(ss) + 0.5) / ss
    xs = (np.arange(x0, x1)[:, None] + off[None, :]).ravel()
    ys = (np.arange(y0, y1)[:, None] + off[None, :]).ravel()
    inside = ((xs[None, :] - cx) ** 2 + (ys[:, None] - cy) ** 2) <= r * r
    cov = inside.reshape(y1 - y0, ss, x1 - x0, ss).mean(axis=(1, 3)).astype(np.float32)
    sub = tex[y0:y1, x0:x1]
    sub *= 1.0 - cov[..., None]
    sub += cov[..., None] * color


def leader_plate_texture(pattern: LeaderPattern, channels: int = 3) -> Texture:
    """The top plate: white border, black square (2a), white square (2b), white cue disc.

    Columns run along L's x (forward), rows along L's y (right); texel (0, 0) is the
    plate corner at (−P/2, −P/2) in L.
    """
    n = PLATE_TEXELS
    P = pattern.plate
    s = n / P  # texels per metre
    tex = np.empty((n, n, channels), dtype=np.float32)
    tex[:] = _to_channels(C_PLATE, channels)
    a, b = pattern.outer / 2, pattern.inner / 2
    c = P / 2
    _paint_rect(tex, (c - a) * s, (c + a) * s, (c - a) * s, (c + a) * s, _to_channels(C_BLACK, channels))
    _paint_rect(tex, (c - b) * s, (c + b) * s, (c - b) * s, (c + b) * s, _to_channels(C_PLATE, channels))
    cue = pattern.cue_center_L
    _paint_disc(tex, (c + cue[0]) * s, (c + cue[1]) * s, pattern.cue_radius * s,
                _to_channels(C_PLATE, channels))
    return Texture.from_image(np.clip(tex + 0.5, 0, 255).astype(np.uint8), P / n)


def marker_texture(dictionary, marker_id: int, size_m: float, dict_name: str,
                   channels: int = 3) -> Texture:
    """An ArUco marker with its white quiet zone; texel 0 is the quiet zone's corner."""
    m = modules(dict_name)
    bits = cv2.aruco.generateImageMarker(dictionary, marker_id, m * TEXELS_PER_MODULE,
                                         borderBits=1)
    q = QUIET_ZONE_MODULES * TEXELS_PER_MODULE
    img = cv2.copyMakeBorder(bits, q, q, q, q, cv2.BORDER_CONSTANT, value=255)
    lo, hi = _to_channels(C_BLACK, channels), _to_channels(C_MARKER_WHITE, channels)
    f = (img.astype(np.float32) / 255.0)[..., None]
    tex = np.clip(lo + f * (hi - lo) + 0.5, 0, 255).astype(np.uint8)
    return Texture.from_image(tex, size_m / (m * TEXELS_PER_MODULE))


def _periodic_cubic(lowres: np.ndarray, n: int, m: int = 2) -> np.ndarray:
    """``lowres`` (c×c, one period) upsampled bicubically to n×n as one period of its
    periodic extension: the middle tile of a 3×3 tiling resized to 3n×3n, computed from
    the tile with ``m`` cells of its wrapped neighbours around it (bicubic reaches two
    cells), resized to (c + 2m)·n/c.  The scale is the same, n/c, a power of two here, so
    every output pixel's source coordinate and taps are the same and so are the bits
    (tests/test_render.py), at 1/10 of the pixels (≈ 1 s less at each scene's start)."""
    c = lowres.shape[0]
    r = n // c
    if r * c != n:  # not a whole number of texels per cell: the 3×3 tiling itself
        up = cv2.resize(np.tile(lowres, (3, 3)), (3 * n, 3 * n), interpolation=cv2.INTER_CUBIC)
        return up[n:2 * n, n:2 * n]
    s = (c + 2 * m) * r
    up = cv2.resize(np.pad(lowres, m, mode="wrap"), (s, s), interpolation=cv2.INTER_CUBIC)
    return up[m * r:m * r + n, m * r:m * r + n]


def ground_tile_texture(seed: int, texel: float, channels: int = 3) -> Texture:
    """A periodic grass-and-soil tile of GROUND_TILE_TEXELS², drawn with BORDER_WRAP."""
    rng = np.random.default_rng(seed)
    n = GROUND_TILE_TEXELS
    acc = np.zeros((n, n), dtype=np.float32)
    for cells, amp in ((16, 22.0), (64, 12.0), (256, 8.0)):
        lowres = rng.standard_normal((cells, cells)).astype(np.float32)
        acc += amp * _periodic_cubic(lowres, n)
    acc += 6.0 * rng.standard_normal((n, n)).astype(np.float32)
    # Blur with wrap-around by padding periodically (GaussianBlur has no BORDER_WRAP).
    p = 8
    acc = cv2.GaussianBlur(np.pad(acc, p, mode="wrap"), (0, 0), 0.7)[p:-p, p:-p]
    base = _to_channels((70, 118, 104), channels)  # olive grass
    soil = _to_channels((88, 110, 136), channels) - base
    mix = np.clip(0.5 + acc / 60.0, 0.0, 1.0)[..., None]
    tex = base + mix * soil + (acc[..., None] * 0.6)
    tile = Texture.from_image(np.clip(tex + 0.5, 0, 255).astype(np.uint8), texel)
    # Each level holds its tile 2×2 (see _draw_ground); halving a periodic tile of even
    # size keeps it periodic, so the levels stay consistent.
    tile.single = tile.levels  # one period per level, for the BORDER_WRAP fallback
    tile.levels = [np.ascontiguousarray(np.tile(lv, (2, 2, 1))) for lv in tile.levels]
    return tile


def _bake_marker_exact(atlas, mk, q, lo, texel, bits, channels):
    """Paint an axis-aligned marker (with its quiet zone) into the atlas with exact area
    coverage: texel value = Cy · colours · Cxᵀ, Cx/Cy the coverage of each module's
    columns/rows over each texel.  No resampling, so the corners stay exact."""
    n = bits.shape[0]
    x0 = (q.o[0] - lo[0]) / texel  # quiet-zone corner in texel units (x → columns)
    y0 = (q.o[1] - lo[1]) / texel
    w = q.w / texel
    c0, c1 = int(math.floor(x0)), int(math.ceil(x0 + w))
    r0, r1 = int(math.floor(y0)), int(math.ceil(y0 + w))
    edges = np.linspace(0.0, w, n + 1)
    cols = np.arange(c0, c1, dtype=np.float64) - x0
    rows = np.arange(r0, r1, dtype=np.float64) - y0
    Cx = np.clip(np.minimum(cols[:, None] + 1, edges[None, 1:]) -
                 np.maximum(cols[:, None], edges[None, :-1]), 0.0, 1.0)
    Cy = np.clip(np.minimum(rows[:, None] + 1, edges[None, 1:]) -
                 np.maximum(rows[:, None], edges[None, :-1]), 0.0, 1.0)
    lo_c, hi_c = _to_channels(C_BLACK, channels), _to_channels(C_MARKER_WHITE, channels)
    white = Cy @ bits.astype(np.float64) @ Cx.T  # fraction of each texel that is white
    cover = np.outer(Cy.sum(axis=1), Cx.sum(axis=1))  # fraction covered by the marker
    view = atlas[r0:r1, c0:c1].astype(np.float32)
    val = lo_c[None, None, :] * (cover - white)[..., None] + hi_c[None, None, :] * white[..., None]
    view = view * (1.0 - cover[..., None]) + val
    atlas[r0:r1, c0:c1] = np.clip(view + 0.5, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- scene


@dataclass
class _Quad:
    texture: Texture
    o: np.ndarray  # plane origin (texel (0,0) corner) in I
    e1: np.ndarray  # direction of texture columns in I (unit)
    e2: np.ndarray  # direction of texture rows in I (unit)
    w: float  # extent along e1, m
    h: float  # extent along e2, m


class Scene:
    """Textures and static geometry, built once per scenario; :func:`render` draws it.

    Markers are baked into a ground *atlas* (ground tile plus markers, ``atlas_texel``
    per texel) that covers the marker field; a frame is then one warp of the atlas.
    Where the atlas would be magnified (texels larger than ``detail`` pixels: the camera
    is close), the markers in view are drawn again from their own high-resolution
    textures, so corners stay sharp down to the 1 m start.

    The atlas reaches ``atlas_margin`` (m) of bare ground beyond the outermost markers:
    a view that the atlas wholly covers skips the full-frame warp of the ground tile
    under it (one warp a frame instead of two).  8 m covers the track-circle flight's
    views from 10-12 m up (a footprint's half-diagonal is ≈ 0.8 × the height), where
    0.5 m left more than half of them to two warps (issue 12, docs/TRACKING.md).
    """

    def __init__(self, *, channels: int = 1, ground_texel: float = 0.02, seed: int = 1,
                 markers: list[Marker] = (), aruco_dictionary: str = "DICT_4X4_250",
                 pattern: LeaderPattern | None = None, atlas_texel: float = 0.01,
                 detail: float = 1.0, atlas_margin: float = 8.0):
        self.channels = channels
        self.ground = ground_tile_texture(seed, ground_texel, channels)
        self.markers = list(markers)
        self.aruco_dictionary = aruco_dictionary
        self.detail = detail
        self.atlas_margin = float(atlas_margin)
        self._marker_quads = []
        self.atlas = None
        if self.markers:
            d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, aruco_dictionary))
            self._marker_bits = {}
            for mk in self.markers:
                tex = marker_texture(d, mk.id, mk.size, aruco_dictionary, channels)
                m = modules(aruco_dictionary)
                bits = cv2.aruco.generateImageMarker(d, mk.id, m, borderBits=1)
                self._marker_bits[mk.id] = np.pad(bits > 127, QUIET_ZONE_MODULES,
                                                  constant_values=True)  # True = white
                q = mk.quiet_size(aruco_dictionary)
                c, sn = math.cos(mk.yaw), math.sin(mk.yaw)
                e1, e2 = np.array([c, sn, 0.0]), np.array([-sn, c, 0.0])
                o = np.array([mk.center[0], mk.center[1], 0.0]) - 0.5 * q * (e1 + e2)
                self._marker_quads.append(_Quad(tex, o, e1, e2, q, q))
            self._quad_corners = np.array([_quad_corners(q) for q in self._marker_quads])
            self.atlas, self.atlas_origin = self._bake_atlas(atlas_texel)
        self.pattern = pattern
        self.plate = leader_plate_texture(pattern, channels) if pattern else None
        self.sky = _to_channels(C_SKY, channels)
        self.body = _to_channels(C_BODY, channels)

    def _bake_atlas(self, texel):
        pts = self._quad_corners.reshape(-1, 3)
        margin = self.atlas_margin
        lo = np.floor((pts[:, :2].min(axis=0) - margin) / texel) * texel
        hi = pts[:, :2].max(axis=0) + margin
        n = np.ceil((hi - lo) / texel / 64.0).astype(int) * 64  # divisible for mip levels
        w, h = int(n[0]), int(n[1])
        # The ground tile, resampled onto the atlas grid: atlas texel centre (i, j) is the
        # plane point lo + (i + ½, j + ½)·texel, i.e. tile texel centre coordinates
        # (lo/g + (i + ½)·r − ½) with r = texel / g.texel.
        g = self.ground
        r = texel / g.texel
        M = np.array([[r, 0.0, lo[0] / g.texel + 0.5 * r - 0.5],
                      [0.0, r, lo[1] / g.texel + 0.5 * r - 0.5], [0.0, 0.0, 1.0]])
        img = cv2.warpPerspective(g.levels[0], M, (w, h),
                                  flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_WRAP)
        img = img.reshape(h, w, -1)
        # Plane (x, y) → atlas texel centre: ((x − lo)/texel − 0.5).
        P = np.array([[1 / texel, 0, -lo[0] / texel - 0.5],
                      [0, 1 / texel, -lo[1] / texel - 0.5], [0, 0, 1.0]])
        for mk, q in zip(self.markers, self._marker_quads):
            if abs(math.remainder(mk.yaw, math.pi / 2)) < 1e-12:
                _bake_marker_exact(img, mk, q, lo, texel, self._marker_bits[mk.id],
                                   self.channels)
            else:  # not axis-aligned: resample its texture
                Hq = P @ np.array([[q.e1[0], q.e2[0], q.o[0]], [q.e1[1], q.e2[1], q.o[1]],
                                   [0, 0, 1.0]])
                uv = (P @ np.column_stack((_quad_corners(q)[:, :2], np.ones(4))).T).T[:, :2]
                _warp_texture(img, q.texture, Hq, uv, q.w * q.h)
        return Texture.from_image(img, texel), np.array([lo[0], lo[1], 0.0])

    @classmethod
    def from_scenario(cls, sc, with_leader: bool | None = None) -> "Scene":
        from vtrack.vehicle.world.ground import layout_markers

        if with_leader is None:
            with_leader = sc.mode == "leader-follow"
        L = sc.leader
        pattern = LeaderPattern(L.pattern_outer_m, L.pattern_inner_m, L.plate_margin_m,
                                L.height_m) if with_leader else None
        return cls(channels=3 if sc.camera.color else 1, ground_texel=sc.ground.texture_m_per_px,
                   seed=sc.seed, markers=layout_markers(sc.ground),
                   aruco_dictionary=sc.ground.aruco_dictionary, pattern=pattern)

    def leader_quad(self, leader: LeaderState) -> _Quad:
        P = self.pattern.plate
        e1, e2 = leader.R_I_L[:, 0], leader.R_I_L[:, 1]
        o = leader.x_IL_I - 0.5 * P * (e1 + e2)
        return _Quad(self.plate, o, e1, e2, P, P)


# --------------------------------------------------------------------------- drawing


def _shoelace(uv):
    x, y = uv[:, 0], uv[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _warp_texture(dst, tex: Texture, H_plane, uv, tex_area_m2):
    """Warp ``tex`` into ``dst`` through the plane→pixel homography ``H_plane``.

    ``uv`` are the pixel positions of the texture's corners (for the ROI and the mip
    level), ``tex_area_m2`` its plane area.  Pixels outside the texture are untouched.
    """
    Hd, Wd = dst.shape[:2]
    x0 = max(0, int(math.floor(uv[:, 0].min())) - 1)
    x1 = min(Wd, int(math.ceil(uv[:, 0].max())) + 2)
    y0 = max(0, int(math.floor(uv[:, 1].min())) - 1)
    y1 = min(Hd, int(math.ceil(uv[:, 1].max())) + 2)
    if x1 <= x0 or y1 <= y0:
        return False
    area_px = _shoelace(uv)
    if area_px < 0.5:
        return False
    L = tex.level_for(math.sqrt(tex_area_m2 / (tex.texel ** 2) / area_px))
    H = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]]) @ H_plane \
        @ tex.texel_to_plane(L)
    cv2.warpPerspective(tex.levels[L], H, (x1 - x0, y1 - y0), dst=dst[y0:y1, x0:x1],
                        flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
    return True


def _quad_corners(q: _Quad) -> np.ndarray:
    return np.array([q.o, q.o + q.w * q.e1, q.o + q.w * q.e1 + q.h * q.e2, q.o + q.h * q.e2])


def _draw_quad(img, K, x_IC, R_I_C, q: _Quad, near=0.05):
    m = (_quad_corners(q) - x_IC) @ R_I_C
    if np.any(m[:, 2] < near):
        return False  # behind or touching the camera: not drawn
    uv = np.column_stack((K.fx * m[:, 0] / m[:, 2] + K.cx, K.fy * m[:, 1] / m[:, 2] + K.cy))
    H = plane_homography(K, x_IC, R_I_C, q.o, q.e1, q.e2)
    return _warp_texture(img, q.texture, H, uv, q.w * q.h)


def _ground_level(scene, K, x_IC, R_I_C, tex=None):
    """Mip level for a ground-plane texture from the footprint of the centre pixel."""
    tex = tex or scene.ground
    h = -x_IC[2]
    Ainv = K.A_inv
    pts = []
    for du, dv in ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0)):
        d = R_I_C @ (Ainv @ np.array([K.cx + du, K.cy + dv, 1.0]))
        if d[2] <= 1e-6:
            return 0
        pts.append(x_IC + d * (h / d[2]))
    a = np.cross(pts[1] - pts[0], pts[2] - pts[0])
    return tex.level_for(math.sqrt(float(np.linalg.norm(a))) / tex.texel)


def _sky_polygon(K, R_I_C, W, H, margin=1e-3):
    """Image polygon where rays do not reach the ground (d_z ≤ margin in I), or None."""
    n = (R_I_C @ K.A_inv)[2]  # d_z(u, v) = n · [u, v, 1]
    rect = [(-0.5, -0.5), (W - 0.5, -0.5), (W - 0.5, H - 0.5), (-0.5, H - 0.5)]
    f = [n[0] * u + n[1] * v + n[2] - margin for u, v in rect]
    if all(x > 0 for x in f):
        return None
    out = []
    for i in range(4):
        (u0, v0), (u1, v1) = rect[i], rect[(i + 1) % 4]
        f0, f1 = f[i], f[(i + 1) % 4]
        if f0 <= 0:
            out.append((u0, v0))
        if (f0 <= 0) != (f1 <= 0):
            t = f0 / (f0 - f1)
            out.append((u0 + t * (u1 - u0), v0 + t * (v1 - v0)))
    return np.array(out) if len(out) >= 3 else None


def _draw_leader_body(img, K, x_IC, R_I_C, scene, leader: LeaderState):
    P = scene.pattern.plate
    h = scene.pattern.height
    ex, ey = leader.R_I_L[:, 0], leader.R_I_L[:, 1]
    c = leader.x_IL_I
    top = [c + 0.5 * P * (sx * ex + sy * ey) for sx, sy in ((1, -1), (1, 1), (-1, 1), (-1, -1))]
    light = np.array([0.3, 0.2, -0.93])
    for i in range(4):
        a, b = top[i], top[(i + 1) % 4]
        mid = 0.5 * (a + b)
        n_out = mid - c
        n_out[2] = 0.0
        n_out /= np.linalg.norm(n_out)
        face_center = mid + np.array([0.0, 0.0, 0.5 * h])
        if float(np.dot(x_IC - face_center, n_out)) <= 0.0:
            continue
        down = np.array([0.0, 0.0, h])
        pts = np.array([a, b, b + down, a + down])
        m = (pts - x_IC) @ R_I_C
        if np.any(m[:, 2] < 0.05):
            continue
        uv = np.column_stack((K.fx * m[:, 0] / m[:, 2] + K.cx, K.fy * m[:, 1] / m[:, 2] + K.cy))
        shade = 0.55 + 0.45 * max(0.0, -float(np.dot(n_out, light)))
        color = tuple(float(x) for x in scene.body * shade) + (0.0,) * (4 - scene.channels)
        cv2.fillConvexPoly(img, np.round(uv * 16).astype(np.int32), color[:4], cv2.LINE_AA, 4)


def _draw_markers(img, K, x_IC, R_I_C, scene: Scene):
    """The atlas, then high-resolution markers where the atlas would look blurred."""
    at = scene.atlas
    h, w = at.levels[0].shape[:2]
    aq = _Quad(at, scene.atlas_origin, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]),
               w * at.texel, h * at.texel)
    zc = ((_quad_corners(aq) - x_IC) @ R_I_C)[:, 2]
    if np.all(zc > 0.05):
        if not _draw_quad(img, K, x_IC, R_I_C, aq):
            return
    else:
        # Part of the atlas is behind the camera: warp the whole frame (pixels above the
        # horizon are covered by the sky afterwards).
        L = _ground_level(scene, K, x_IC, R_I_C, at)
        H = plane_homography(K, x_IC, R_I_C, aq.o, aq.e1, aq.e2) @ at.texel_to_plane(L)
        cv2.warpPerspective(at.levels[L], H, (K.width, K.height), dst=img,
                            flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
    m = (scene._quad_corners - x_IC) @ R_I_C  # N×4×3 in C
    z = m[..., 2]
    ok = np.all(z > 0.05, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K.fx * m[..., 0] / z + K.cx
        v = K.fy * m[..., 1] / z + K.cy
    ok &= (u.max(axis=1) > 0) & (u.min(axis=1) < K.width) & (v.max(axis=1) > 0) & \
          (v.min(axis=1) < K.height)
    # Atlas texel footprint in pixels at each marker: f · texel / depth.
    ok &= (K.fx * at.texel / np.maximum(z.min(axis=1), 1e-9)) > scene.detail
    for i in np.flatnonzero(ok):
        q = scene._marker_quads[i]
        uv = np.column_stack((u[i], v[i]))
        _warp_texture(img, q.texture, plane_homography(K, x_IC, R_I_C, q.o, q.e1, q.e2), uv,
                      q.w * q.h)


def _ground_footprint(K, x_IC, R_I_C):
    """Ground points (x, y) of the four image corners, or None if a ray misses the ground."""
    Ainv = K.A_inv
    pts = []
    for u, v in ((-0.5, -0.5), (K.width - 0.5, -0.5), (K.width - 0.5, K.height - 0.5),
                 (-0.5, K.height - 0.5)):
        d = R_I_C @ (Ainv @ np.array([u, v, 1.0]))
        if d[2] <= 1e-6:
            return None
        pts.append(x_IC[:2] + d[:2] * (-x_IC[2] / d[2]))
    return np.array(pts)


def _draw_ground(out, K, x_IC, R_I_C, scene):
    """The periodic ground tile over the whole frame.

    The ground texture holds the tile 2×2.  When the view's footprint fits inside that,
    the homography is shifted by whole tile periods so every pixel samples inside the
    texture: OpenCV's fast path (BORDER_WRAP sends each pixel through the border code and
    is 3-5× slower).  Larger footprints (high up, near the horizon) fall back to wrapping.
    """
    g = scene.ground
    L = _ground_level(scene, K, x_IC, R_I_C)
    H = plane_homography(K, x_IC, R_I_C, np.zeros(3), np.array([1.0, 0, 0]),
                         np.array([0, 1.0, 0])) @ g.texel_to_plane(L)
    tex = g.levels[L]
    period = tex.shape[0] // 2  # texels of one tile at this level
    fp = _ground_footprint(K, x_IC, R_I_C)
    if fp is not None:
        c = fp / (g.texel * (1 << L)) - 0.5  # texel coordinates at level L
        k = np.floor(c.min(axis=0) / period) * period
        if np.all(c.max(axis=0) - k < 2 * period - 2):
            H = H @ np.array([[1.0, 0.0, k[0]], [0.0, 1.0, k[1]], [0.0, 0.0, 1.0]])
            cv2.warpPerspective(tex, H, (K.width, K.height), dst=out, flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REPLICATE)
            return
    cv2.warpPerspective(g.single[L], H, (K.width, K.height), dst=out,
                        flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)


def _atlas_covers_view(scene, K, x_IC, R_I_C) -> bool:
    if scene.atlas is None:
        return False
    h, w = scene.atlas.levels[0].shape[:2]
    lo = scene.atlas_origin[:2]
    hi = lo + np.array([w, h]) * scene.atlas.texel
    fp = _ground_footprint(K, x_IC, R_I_C)
    return fp is not None and bool(np.all((fp > lo) & (fp < hi)))


def render(scene: Scene, K: Intrinsics, x_IC_I: np.ndarray, R_I_C: np.ndarray,
           leader: LeaderState | None = None, out: np.ndarray | None = None) -> np.ndarray:
    """The ideal (noise-free) image seen by a camera at ``x_IC_I`` with attitude ``R_I_C``.

    ``R_I_C`` is R_C^I (camera → inertial).  A camera below 1 cm above the ground is
    drawn as if it were at 1 cm.  Returns an H×W×channels uint8 image (BGR for colour).
    """
    W, H = K.width, K.height
    if out is None:
        out = np.empty((H, W, scene.channels), dtype=np.uint8)
    x_IC = np.array(x_IC_I, dtype=float)
    if x_IC[2] > -0.01:
        x_IC[2] = -0.01
    if out.ndim == 2:
        out = out[..., None]
    # Ground: full frame, infinite by wrapping the tile — unless the atlas (which holds
    # the same tile) covers the whole view.
    if not _atlas_covers_view(scene, K, x_IC, R_I_C):
        _draw_ground(out, K, x_IC, R_I_C, scene)
    if scene.atlas is not None:
        _draw_markers(out, K, x_IC, R_I_C, scene)
    if leader is not None and scene.pattern is not None:
        _draw_leader_body(out, K, x_IC, R_I_C, scene, leader)
        _draw_quad(out, K, x_IC, R_I_C, scene.leader_quad(leader))
    sky = _sky_polygon(K, R_I_C, W, H)
    if sky is not None:
        color = tuple(float(x) for x in scene.sky)
        cv2.fillConvexPoly(out, np.round(sky * 16).astype(np.int32), color, cv2.LINE_AA, 4)
    return out


class NoiseBank:
    """Additive Gaussian sensor noise (σ in digital numbers), cheap per frame.

    A few noise fields are drawn once, slightly larger than the image; each frame adds a
    randomly chosen field at a random offset.  Spatially it is white Gaussian noise of
    the given σ; temporally, frames draw from a finite set of shifted fields.

    Each field n (whole DN) is kept as its positive and negative parts, n⁺ = max(n, 0)
    and n⁻ = max(−n, 0) in uint8, so a frame is two saturating uint8 operations in place,
    sat(sat(img + n⁺) − n⁻), which equals sat(img + n) exactly (only one part is non-zero
    at a pixel, and a part beyond 255 saturates either way): no int16 image.
    """

    def __init__(self, shape, sigma: float, rng: np.random.Generator, count: int = 4,
                 pad: int = 64):
        self.sigma = float(sigma)
        self.pad = pad
        self.rng = rng
        h, w = shape[:2]
        c = shape[2] if len(shape) > 2 else 1
        self.fields = []  # (n⁺, n⁻), each (h + pad)×(w + pad)×c uint8
        for _ in range(count if sigma > 0 else 0):
            n = np.round(rng.standard_normal((h + pad, w + pad, c)) * sigma)
            self.fields.append((np.clip(n, 0, 255).astype(np.uint8),
                                np.clip(-n, 0, 255).astype(np.uint8)))

    def apply(self, img: np.ndarray) -> np.ndarray:
        """``img`` (H×W or H×W×c uint8) plus noise, in place; returns it."""
        if not self.fields:
            return img
        if not img.flags.c_contiguous:
            img = np.ascontiguousarray(img)
        h, w = img.shape[:2]
        c = 1 if img.ndim == 2 else img.shape[2]
        pos, neg = self.fields[int(self.rng.integers(len(self.fields)))]
        dy, dx = (int(v) for v in self.rng.integers(0, self.pad, size=2))
        view = img.reshape(h, w * c)  # a view (contiguous): the channels side by side
        p = pos[dy:dy + h, dx:dx + w].reshape(h, w * c)  # rows strided, each contiguous
        n = neg[dy:dy + h, dx:dx + w].reshape(h, w * c)
        cv2.add(view, p, dst=view)
        cv2.subtract(view, n, dst=view)
        return img
