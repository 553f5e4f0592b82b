"""Static ground features for trajectory tracking (seed Appendix I): a field of ArUco markers.

Why coded markers, and why this layout (docs/WORLD.md has the numbers):
- Appendix I needs the current, the desired and the reference image to share at least
  four coplanar features at every instant.  ArUco markers each give four corners with a
  unique id, so correspondence across the three images is by id, never by guessing, at
  any yaw; and OpenCV detects them (``cv2.aruco``) with sub-pixel corner refinement.
- The path is a 25 m circle at 10 m; from 10 m the 640×480, f = 500 px camera sees
  12.8 m × 9.6 m of ground.  Three rings of 2 m markers, 4 m apart, at 21, 25 and 29 m
  from the circle's centre keep several whole markers in view even off the path.
- The seed's start is [−1, 1, −1]: one metre up, the camera sees only 1.3 m × 0.96 m.
  A launch pad of 0.35 m markers (0.5 m pitch, the start between four of them) fills
  that view; a grid of 1 m markers (1.5 m pitch) bridges from 2.6 m up to the rings.
- The reference F* is one nadir survey image of the whole field from 60 m with its own,
  higher-resolution intrinsics (4000×4000 px, f = 3600 px, 1.7 cm/px): every marker,
  down to the 0.35 m ones (21 px), is resolved in it, so each live frame and each desired
  frame relates to the same F* through the markers they share.

Markers lie flat on the ground (z = 0 in I), axis-aligned (yaw 0), so the image of a
marker seen by a level, yaw-0, nadir camera is the marker itself, unmirrored.  The
physical ``size`` is the side of the black square (ArUco's marker length); each marker
has a white quiet zone one module wide around it.  Corner order is ArUco's: the marker
image's top-left, top-right, bottom-right, bottom-left.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Marker", "layout_markers", "marker_corners_I", "dictionary_size",
           "QUIET_ZONE_MODULES"]

QUIET_ZONE_MODULES = 1  # white modules around the black border, each side

_DICT_BITS = {"DICT_4X4_250": 4, "DICT_5X5_250": 5, "DICT_6X6_250": 6, "DICT_4X4_1000": 4}
_DICT_SIZE = {"DICT_4X4_250": 250, "DICT_5X5_250": 250, "DICT_6X6_250": 250,
              "DICT_4X4_1000": 1000}


def dictionary_size(name: str) -> int:
    return _DICT_SIZE[name]


def modules(name: str) -> int:
    """Modules across a marker including its black border (4×4 bits → 6)."""
    return _DICT_BITS[name] + 2


@dataclass(frozen=True)
class Marker:
    id: int
    center: tuple  # (x, y) in I, m
    size: float  # side of the black square, m
    yaw: float = 0.0  # rad, about I's down axis

    def quiet_size(self, dictionary: str) -> float:
        """Side of the marker with its white quiet zone, m."""
        m = modules(dictionary)
        return self.size * (m + 2 * QUIET_ZONE_MODULES) / m


def marker_corners_I(m: Marker) -> np.ndarray:
    """4×3 corners of the black square in I, ArUco order (TL, TR, BR, BL of the image)."""
    c, s = math.cos(m.yaw), math.sin(m.yaw)
    eu, ev = np.array([c, s]), np.array([-s, c])  # marker image: u (columns), v (rows)
    h = m.size / 2.0
    ctr = np.asarray(m.center, dtype=float)
    pts = [ctr - h * eu - h * ev, ctr + h * eu - h * ev, ctr + h * eu + h * ev,
           ctr - h * eu + h * ev]
    return np.column_stack((np.array(pts), np.zeros(4)))


def _grid_positions(g):
    out = []
    n = [int(math.floor(e / g.pitch_m + 1e-9)) + 1 for e in g.extent_m]
    for i in range(n[0]):
        for j in range(n[1]):
            out.append((g.center_m[0] + (i - (n[0] - 1) / 2) * g.pitch_m,
                        g.center_m[1] + (j - (n[1] - 1) / 2) * g.pitch_m))
    return out


def _ring_positions(r):
    n = max(1, int(math.floor(2 * math.pi * r.radius_m / r.spacing_m)))
    return [(r.center_m[0] + r.radius_m * math.cos(2 * math.pi * k / n),
             r.center_m[1] + r.radius_m * math.sin(2 * math.pi * k / n)) for k in range(n)]


def layout_markers(ground) -> list[Marker]:
    """Place the markers of a :class:`vtrack.config.schema.Ground` section.

    Layers (grids first, then rings, in file order) are placed in turn.  Within a layer
    the spacing must leave the quiet zones apart (an error naming the key otherwise);
    a marker whose quiet zone comes within ``marker_clearance_m`` of a marker of an
    earlier layer is left out, so a coarse layer leaves room for the fine one it
    overlaps.  Ids follow placement order; more markers than the dictionary holds is an
    error.
    """
    dictionary = ground.aruco_dictionary
    layers = [(f"ground.grids[{i}]", "pitch_m", g.pitch_m, g.marker_size_m, _grid_positions(g))
              for i, g in enumerate(ground.grids)]
    # Adjacent ring markers are a chord apart, in any direction: axis-aligned squares
    # then stay apart only if chord / √2 ≥ quiet size (the worst case is at 45°).
    layers += [(f"ground.rings[{i}]", "spacing_m",
                2 * r.radius_m * math.sin(math.pi / max(2, len(pos))) / math.sqrt(2.0),
                r.marker_size_m, pos)
               for i, r in enumerate(ground.rings) for pos in [_ring_positions(r)]]
    placed: list[Marker] = []
    for key, what, spacing, size, positions in layers:
        q = Marker(0, (0.0, 0.0), size).quiet_size(dictionary)
        if spacing < q - 1e-9:
            raise ValueError(f"{key}.{what}: markers of {size:g} m with their quiet zone "
                             f"({q:.3g} m) need a larger {what}, got {spacing:.3g}")
        earlier = list(placed)
        for x, y in positions:
            lim_clear = ground.marker_clearance_m
            if all(abs(m.center[0] - x) >= (q + m.quiet_size(dictionary)) / 2 + lim_clear or
                   abs(m.center[1] - y) >= (q + m.quiet_size(dictionary)) / 2 + lim_clear
                   for m in earlier):
                placed.append(Marker(len(placed), (x, y), size))
    if len(placed) > dictionary_size(dictionary):
        raise ValueError(f"ground: {len(placed)} markers placed but {dictionary} holds only "
                         f"{dictionary_size(dictionary)}; use a larger dictionary or fewer "
                         "markers")
    return placed
