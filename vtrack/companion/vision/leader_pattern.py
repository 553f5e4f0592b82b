"""Find the leader's eight features in a grey image, with sub-pixel accuracy and a unique
correspondence at any yaw.

The pattern (simulator/world/leader.py, docs/WORLD.md): a black square (outer corners
0-3) on a white plate, a white square inside it (inner corners 4-7) and a white disc,
the cue, in the black ring on the front side.  Feature order is the leader frame's
(front-left, front-right, back-right, back-left), outer then inner; seen from above,
0 → 1 → 2 → 3 runs with positive signed area in image (u, v) coordinates.

Steps:
1. Threshold (Otsu, within a search window when tracking) and take contours with their
   holes: the outer square is a dark region with a large four-sided hole (the inner
   square) and a small round hole (the cue).
2. Sub-pixel corners: each side of each square is located by searching, along its
   normal, for the edge of the expected polarity (parabolic peak of the signed
   gradient) at several points, fitting a line to those edge points with outlier
   rejection, and intersecting neighbouring lines.  Unlike corner detectors on
   L-shaped corners this has no systematic pull into the square.
3. Correspondence: the side of the outer square nearest the cue is the front side;
   its first corner in positive orientation is feature 0.  Inner corner k is the one
   nearest outer corner k.  Without the cue, the previous frame's labels are carried
   over by continuity if given, otherwise the frame is refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .result import Reason, VisionError

__all__ = ["PatternDetection", "detect_pattern", "signed_area", "refine_quad", "refine_quads"]

SMOOTH = True
_POLARITY = np.array([True, False])  # outer square dark inside, inner light
# a quad's corners taken one on (np.roll(q, -1, axis=1)) and one back (np.roll(q, 1, axis=1)):
# the same values, without np.roll's Python (≈ 10 µs a call)
_NEXT, _PREV = np.array([1, 2, 3, 0]), np.array([3, 0, 1, 2])
_FRACTIONS: dict = {}


def _fractions(band: float, n: int) -> np.ndarray:
    """``np.linspace(band, 1 − band, n)``, made once per (band, n) (≈ 40 µs a call;
    read only)."""
    key = (float(band), int(n))
    fr = _FRACTIONS.get(key)
    if fr is None:
        fr = np.linspace(band, 1.0 - band, n)
        fr.flags.writeable = False
        if len(_FRACTIONS) > 32:
            _FRACTIONS.clear()
        _FRACTIONS[key] = fr
    return fr


@dataclass
class PatternDetection:
    points: np.ndarray  # 8×2 image coordinates (px), feature order
    cue: np.ndarray | None  # cue centre (px) or None if labels came from continuity
    bbox: tuple  # (x0, y0, x1, y1) of the outer square
    side_px: float  # mean side of the outer square (px)
    edge_rms_px: float  # RMS of edge points about their fitted lines


def signed_area(pts: np.ndarray) -> float:
    """Shoelace area, positive for the pattern's feature order (u right, v down)."""
    x, y = pts[:, 0], pts[:, 1]
    return 0.5 * float(x[:-1] @ y[1:] - y[:-1] @ x[1:] + x[-1] * y[0] - y[-1] * x[0])


def _quad(contour, eps_frac=0.04):
    peri = cv2.arcLength(contour, True)
    approx = cv2.approxPolyDP(contour, eps_frac * peri, True).reshape(-1, 2).astype(np.float64)
    if len(approx) != 4 or not cv2.isContourConvex(approx.astype(np.float32)):
        return None
    if signed_area(approx) < 0:
        approx = approx[::-1].copy()
    return approx


def _bilinear(img, xs, ys):
    """Sample ``img`` at float coordinates (arrays of the same shape)."""
    mx = xs.astype(np.float32, copy=False)
    my = ys.astype(np.float32, copy=False)
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
                     ).astype(np.float64)


def refine_quad(img, quad, dark_inside: bool, n_samples=24, band=0.12, step=0.5):
    """Sub-pixel lines for the four sides of ``quad`` and their intersections.

    ``dark_inside``: the square is darker than its surroundings (outer square) or
    lighter (the inner white square inside the black ring).  All four sides are
    sampled in one ``remap``; each side's edge points get a total-least-squares line
    (closed-form 2×2 eigenvector), refitted once without points beyond 2.5σ.
    Returns (corners 4×2, RMS of edge points about their lines in px).  One quad of
    :func:`refine_quads`, raising its reason.
    """
    c, rms, why = refine_quads(img, np.asarray(quad, np.float64)[None], dark_inside,
                               n_samples, band, step)
    if why[0] is not None:
        raise VisionError(*why[0])
    return c[0], float(rms[0])


def refine_quads(img, quads, dark_inside, n_samples=24, band=0.12, step=0.5,
                 half_px: float | None = None, dither: bool = False):
    """:func:`refine_quad` for N quads at once (image coordinates, px, u right / v down;
    each quad's corners in positive orientation, N×4×2).

    ``dark_inside``: one bool for all quads, or one per quad (the leader's outer and
    inner squares are refined together).  Each quad's search half-width is 5 % of its
    shortest side (2.5-10 px), or ``half_px`` (for quads already known to within a pixel
    or two).  All quads share one ``remap`` and one vectorised line fit, each with its
    own number of samples across its edges (a quad's samples beyond its own half-width
    are masked out of its peak search), so the result for each quad is exactly
    :func:`refine_quad`'s.  ``dither``: the samples across each edge start at a phase that runs through
    one sample step along the side, so that the sub-pixel peak's bias, which depends on
    where the edge falls between two samples (peak locking), averages out in the line
    fit instead of repeating when the starting quad is already on the edges (measured on
    the model-rung track-circle flight of bench/ground_vision.py, corner error against
    the true projection: 0.075 px median with one phase, 0.071 px dithered, 0.066 px when
    starting from ArUco's corners).  Returns (corners N×4×2, edge RMS (N,) px,
    reasons: a list with None for a refined quad or (Reason, detail) for a refused one,
    whose corners are the input's)."""
    quads = np.asarray(quads, np.float64).reshape(-1, 4, 2)
    n = len(quads)
    out, rms = quads.copy(), np.full(n, np.inf)
    why: list = [None] * n
    if n == 0:
        return out, rms, why
    d = quads[:, _NEXT] - quads  # N×4×2, side i from corner i to i+1
    L = np.hypot(d[..., 0], d[..., 1])
    Lmin = L.min(axis=1)
    half = np.clip(0.05 * Lmin, 2.5, 10.0) if half_px is None else np.full(n, float(half_px))
    K = np.ceil((2 * half + 1e-9) / step).astype(int)  # len(arange(-h, h + 1e-9, step))
    dark = np.broadcast_to(np.asarray(dark_inside, bool), (n,))
    small = Lmin < 8
    for i in np.flatnonzero(small):
        why[i] = (Reason.TOO_SMALL, f"side of {Lmin[i]:.1f} px")
    idx = np.flatnonzero(~small)
    if len(idx) == 0:
        return out, rms, why
    if len(idx) < n:
        quads, d, L, half, K, dark = quads[idx], d[idx], L[idx], half[idx], K[idx], dark[idx]
    c, r, w = _refine_group(img, quads, d, L, half, K, dark, n_samples, band, step, dither)
    out[idx], rms[idx] = c, r
    for j in np.flatnonzero(w):
        why[idx[j]] = (Reason.OCCLUDED, "an edge of the pattern is not visible") \
            if w[j] == 1 else (Reason.COLLINEAR, "neighbouring sides are parallel")
    return out, rms, why


def _refine_group(img, a, d, L, half, K, dark, n_samples, band, step, dither=False):
    """The body of :func:`refine_quads` for M quads with K[m] samples across each edge
    and polarity ``dark[m]``.  Returns (corners M×4×2, edge RMS (M,), code (M,): 0
    refined, 1 occluded, 2 parallel)."""
    M, S = len(a), n_samples
    Kmax = int(K.max())
    t_hat = d / L[..., None]
    n_in = np.empty_like(t_hat)  # positive orientation: inside
    n_in[..., 0], n_in[..., 1] = -t_hat[..., 1], t_hat[..., 0]
    fr = _fractions(band, S)
    offs = -half[:, None] + step * np.arange(Kmax)[None, :]  # M×K, as arange(-half, half, step)
    base = a[:, :, None, :] + fr[None, None, :, None] * d[:, :, None, :]  # M×4×S×2
    o = offs[:, None, None, :]
    if dither:  # sample s of a side starts (s + 0.5)/S − 0.5 of a step further in
        phase = step * ((np.arange(S) + 0.5) / S - 0.5)
        o = o + phase[None, None, :, None]  # M×1×S×K
    mx = (base[..., 0, None] + o * n_in[:, :, None, None, 0]).astype(np.float32)  # M×4×S×K
    my = (base[..., 1, None] + o * n_in[:, :, None, None, 1]).astype(np.float32)
    # The profiles are whole grey levels (remap of a uint8 image), so the gradient and
    # its [1 2 1] smoothing are computed exactly in integers, scaled by 4: every use
    # below (peak position, parabolic offset, the 25 % threshold) is scale-free.
    prof = cv2.remap(img, mx.reshape(M * 4 * S, Kmax), my.reshape(M * 4 * S, Kmax),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.int16)
    g = prof[:, :-1] - prof[:, 1:]  # dark inside: white → black going inward, a positive peak
    for m in np.flatnonzero(~dark):  # light inside: black → white going inward
        g[m * 4 * S:(m + 1) * 4 * S] *= -1
    if SMOOTH:  # [1 2 1]/4: JPEG ringing is finer than an edge
        g = np.concatenate((4 * g[:, :1], g[:, :-2] + 2 * g[:, 1:-1] + g[:, 2:], 4 * g[:, -1:]),
                           axis=1)
    else:
        g = 4 * g
    hi = Kmax - 3  # the last sample a parabola can centre on
    if K.min() < Kmax:  # a quad's own end of its profile, and nothing beyond it
        rows_q = 4 * S  # each quad's profiles are consecutive rows
        for m in np.flatnonzero(K < Kmax):
            r, km = slice(m * rows_q, (m + 1) * rows_q), int(K[m])
            if SMOOTH:
                g[r, km - 2] = 4 * (prof[r, km - 2] - prof[r, km - 1]) * (1 if dark[m] else -1)
            g[r, km - 1:] = np.iinfo(np.int16).min
        hi = np.repeat(K - 3, rows_q)
    k = np.clip(np.argmax(g, axis=1), 1, hi)
    rows = np.arange(len(k))
    g0, g1, g2 = (g[rows, k - 1].astype(np.float64), g[rows, k].astype(np.float64),
                  g[rows, k + 1].astype(np.float64))
    den = g0 - 2 * g1 + g2
    delta = np.clip(np.where(np.abs(den) > 1e-9, 0.5 * (g0 - g2) / np.where(den == 0, 1, den),
                             0.0), -0.5, 0.5)
    off0 = np.repeat(offs[:, 0], 4 * S)
    if dither:
        off0 = off0 + np.tile(phase, 4 * M)
    off_e = (off0 + 0.5 * step + step * (k + delta)).reshape(M, 4, S)
    g1 = g1.reshape(M, 4, S)
    strong = g1 > 0.25 * g1.max(axis=2, keepdims=True)
    pts = base + off_e[..., None] * n_in[:, :, None, :]  # M×4×S×2
    w = strong.astype(np.float64)
    occluded = np.any(strong.sum(axis=2) < 6, axis=1)  # M: a side with < 6 edge points
    w_safe = np.where(w.sum(axis=2, keepdims=True) > 0, w, 1.0)  # refused quads: no NaN
    c, dirn, r = _tls(pts, w_safe)
    # refit once without edge points beyond 2.5σ of their side's line (per quad)
    sig = np.maximum(np.sqrt((w_safe * r * r).sum(axis=2) / w_safe.sum(axis=2)), 0.05)
    w2 = w_safe * (np.abs(r) < 2.5 * sig[..., None])
    refit = np.all(w2.sum(axis=2) >= 4, axis=1)  # M
    w_fin = np.where(refit[:, None, None], w2, w_safe)
    if refit.any():
        c2, dirn2, r2 = _tls(pts, np.where(w_fin.sum(axis=2, keepdims=True) > 0, w_fin, 1.0))
        sel = refit[:, None, None]
        c, dirn, r = np.where(sel, c2, c), np.where(sel, dirn2, dirn), np.where(sel, r2, r)
    # corner i is where side i-1 meets side i
    p1, d1 = c[:, _PREV], dirn[:, _PREV]
    det = d1[..., 0] * (-dirn[..., 1]) + dirn[..., 0] * d1[..., 1]  # M×4
    rr = c - p1
    parallel = np.abs(det) < 1e-6
    s = (rr[..., 0] * (-dirn[..., 1]) + dirn[..., 0] * rr[..., 1]) / np.where(parallel, 1.0, det)
    corners = p1 + s[..., None] * d1
    rms = np.sqrt((w_fin * r * r).sum(axis=(1, 2)) / np.maximum(w_fin.sum(axis=(1, 2)), 1e-12))
    why = np.where(occluded, 1, np.where(parallel.any(axis=1), 2, 0))  # 0 refined
    corners = np.where((why == 0)[:, None, None], corners, a)
    return corners, np.where(why == 0, rms, np.inf), why


def _tls(pts, w):
    """Weighted total-least-squares lines for each side at once (closed form, 2×2):
    ``pts`` (...×S×2), weights (...×S).  Returns centres (...×2), unit directions
    (...×2), signed residuals (...×S)."""
    sw = w.sum(axis=-1)
    c = (w[..., None] * pts).sum(axis=-2) / sw[..., None]
    d = pts - c[..., None, :]
    sxx = (w * d[..., 0] ** 2).sum(axis=-1)
    syy = (w * d[..., 1] ** 2).sum(axis=-1)
    sxy = (w * d[..., 0] * d[..., 1]).sum(axis=-1)
    ang = 0.5 * np.arctan2(2 * sxy, sxx - syy)  # direction of largest spread
    dirn = np.empty(ang.shape + (2,))
    dirn[..., 0], dirn[..., 1] = np.cos(ang), np.sin(ang)
    r = d[..., 0] * (-dirn[..., 1:2]) + d[..., 1] * dirn[..., 0:1]
    return c, dirn, r


def _regions(mask, offset):
    """Dark regions (area ≥ 300 px) of a binary ``mask`` (dark = 255) that have holes:
    (area, contour, quad or None, holes), pattern-like first, in full-image coordinates."""
    contours, hier = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if hier is None:
        return []
    hier = hier[0]
    off_i = offset.astype(np.int32)
    out = []
    # outer contours (no parent in RETR_CCOMP; the others are holes) that have a hole: a
    # region without one is never kept, so the specks of noise are not looked at in Python
    for i in np.flatnonzero((hier[:, 3] == -1) & (hier[:, 2] != -1)).tolist():
        c = contours[i]
        area = cv2.contourArea(c)
        if area < 300:
            continue
        holes = []
        j = hier[i][2]
        while j != -1:
            # the pattern's holes are the inner square (~25 %) and the cue (~1 %)
            if cv2.contourArea(contours[j]) > 0.002 * area:
                holes.append(contours[j] + off_i)
            j = hier[j][0]
        if not holes:
            continue
        x, y, w, h = cv2.boundingRect(c)
        edge = x <= 1 or y <= 1 or x + w >= mask.shape[1] - 1 or y + h >= mask.shape[0] - 1
        q = None if edge else _quad(c)
        out.append((edge, q is None, -area, c + off_i, None if q is None else q + offset, holes))
    # four-sided regions away from the border first: the pattern is usually the first try
    out.sort(key=lambda x: x[:3])
    return [(-o[2], o[3], o[4], o[5]) for o in out]


# Which failure to report when several regions fail: the most pattern-like one's.
_PRIORITY = {Reason.NO_CUE: 0, Reason.OCCLUDED: 0, Reason.TOO_SMALL: 0, Reason.COLLINEAR: 0,
             Reason.OUT_OF_VIEW: 1, Reason.NOT_FOUND: 2}


def _touches(pts, box, m=1.5):
    x0, y0, x1, y1 = box
    return bool(pts[:, 0].min() <= x0 + m or pts[:, 1].min() <= y0 + m or
                pts[:, 0].max() >= x1 - 1 - m or pts[:, 1].max() >= y1 - 1 - m)


def _is_black(img, cpts, holes) -> bool:
    """Is this region as dark as the image's darkest tone (the pattern's black ring),
    rather than mid-grey ground that merely has a lighter hole in it?"""
    mask = np.zeros(img.shape[:2], np.uint8)
    cv2.drawContours(mask, [cpts.astype(np.int32).reshape(-1, 1, 2)], -1, 255, -1)
    cv2.drawContours(mask, holes, -1, 0, -1)
    lo, hi = np.percentile(img[::4, ::4], [1, 99])
    return cv2.mean(img, mask)[0] < lo + 0.25 * (hi - lo)


def detect_pattern(img: np.ndarray, roi=None, prev: np.ndarray | None = None,
                   inner_ratio: float = 0.5) -> PatternDetection:
    """The eight features of the leader's pattern in ``img`` (grey uint8).

    ``roi`` = (x0, y0, x1, y1) restricts the search (tracking); ``prev`` (8×2) are the
    previous frame's features, used to keep labels when the cue is not visible.
    ``inner_ratio`` is the inner/outer side ratio of the pattern (2 m / 4 m).
    Raises :class:`VisionError` with the reason it found nothing trustworthy: of all
    dark regions tried, the reason of the most pattern-like one.
    """
    H, W = img.shape[:2]
    off = np.zeros(2)
    sub = img
    if roi is not None:
        x0, y0, x1, y1 = (int(v) for v in roi)
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(W, x1), min(H, y1)
        if x1 - x0 < 16 or y1 - y0 < 16:
            raise VisionError(Reason.NOT_FOUND, "search window empty")
        sub = img[y0:y1, x0:x1]
        off = np.array([x0, y0], dtype=np.float64)
    window = (off[0], off[1], off[0] + sub.shape[1], off[1] + sub.shape[0])
    _, mask = cv2.threshold(sub, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
    errors = []
    for attempt in range(2):
        if attempt == 1:  # Otsu failed: try the mid-level between the darkest and lightest
            lo, hi = np.percentile(sub[::4, ::4], [1, 99])
            _, mask = cv2.threshold(sub, 0.5 * (lo + hi), 255, cv2.THRESH_BINARY_INV)
        for area, c, q, holes in _regions(mask, off):
            try:
                return _assemble(img, c, q, holes, prev, inner_ratio, window)
            except VisionError as e:
                errors.append(e)
    if errors:
        raise min(errors, key=lambda e: _PRIORITY.get(e.reason, 3))
    raise VisionError(Reason.NOT_FOUND, "no dark region with holes")


def _assemble(img, cpts, quad, holes, prev, inner_ratio, window):
    H, W = img.shape[:2]
    cpts = cpts.reshape(-1, 2).astype(np.float64)
    # A region with a four-sided hole of a plausible size looks like the pattern.
    region_area = cv2.contourArea(cpts.astype(np.float32).reshape(-1, 1, 2))

    def inner_like():
        return any(cv2.contourArea(h) > 0.05 * region_area and _quad(h) is not None
                   for h in holes)

    if _touches(cpts, (0, 0, W, H)):
        if inner_like() and _is_black(img, cpts, holes):
            raise VisionError(Reason.OUT_OF_VIEW, "the pattern touches the image border")
        raise VisionError(Reason.NOT_FOUND, "a dark region at the image border")
    if _touches(cpts, window):
        raise VisionError(Reason.NOT_FOUND, "the pattern leaves the search window")
    if quad is None:
        raise VisionError(Reason.OCCLUDED if inner_like() else Reason.NOT_FOUND,
                          "the outer outline is not four-sided")
    outer_area = abs(signed_area(quad))
    inner_q, cue = None, None
    hole_info = sorted(((cv2.contourArea(h), h) for h in holes), key=lambda x: -x[0])
    for a, h in hole_info:
        if inner_q is None and 0.1 * outer_area < a < 0.5 * outer_area:
            inner_q = _quad(h)
            if inner_q is not None:
                continue
        if cue is None and 0.002 * outer_area < a < 0.04 * outer_area:
            m = cv2.moments(h)
            if m["m00"] > 0:
                peri = cv2.arcLength(h, True)
                roundness = 4 * math.pi * a / (peri * peri) if peri > 0 else 0
                if roundness > 0.6:
                    cue = np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])
    if inner_q is None:
        raise VisionError(Reason.OCCLUDED, "the inner square is not a clean hole of the outer")
    # both squares' edges in one fit: the outer is dark inside, the inner light
    (outer, inner), (rms_o, rms_i), why = refine_quads(img, np.stack((quad, inner_q)),
                                                       _POLARITY)
    for w in why:
        if w is not None:
            raise VisionError(*w)
    rms_o, rms_i = float(rms_o), float(rms_i)
    # geometry sanity: inner centred in outer, in the expected proportion
    side = float(np.mean([np.hypot(*(outer[i] - outer[(i + 1) % 4])) for i in range(4)]))
    ratio = math.sqrt(abs(signed_area(inner)) / abs(signed_area(outer)))
    if not 0.5 * inner_ratio < ratio < 1.5 * inner_ratio:
        raise VisionError(Reason.OCCLUDED, f"inner/outer size ratio {ratio:.2f}")
    if np.linalg.norm(inner.mean(axis=0) - outer.mean(axis=0)) > 0.25 * side:
        raise VisionError(Reason.OCCLUDED, "inner square is not centred in the outer one")
    # correspondence
    if cue is not None:
        mids = [0.5 * (outer[i] + outer[(i + 1) % 4]) for i in range(4)]
        k = int(np.argmin([np.linalg.norm(cue - m) for m in mids]))
        outer = np.roll(outer, -k, axis=0)
    elif prev is not None:
        k = int(np.argmin([np.sum(np.linalg.norm(np.roll(outer, -j, axis=0) - prev[:4], axis=1))
                           for j in range(4)]))
        outer = np.roll(outer, -k, axis=0)
    else:
        raise VisionError(Reason.NO_CUE, "cannot tell the pattern's front side")
    d = np.linalg.norm(outer[:, None, :] - inner[None, :, :], axis=2)
    idx = np.argmin(d, axis=1)
    if len(set(idx.tolist())) != 4:
        raise VisionError(Reason.OCCLUDED, "inner and outer corners do not pair up")
    pts = np.vstack((outer, inner[idx]))
    x0, y0 = cpts.min(axis=0)
    x1, y1 = cpts.max(axis=0)
    return PatternDetection(pts, cue, (float(x0), float(y0), float(x1), float(y1)), side,
                            max(rms_o, rms_i))
