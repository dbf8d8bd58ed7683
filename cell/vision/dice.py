"""Coloured dice and the corners of their top faces, for teach-by-showing.

:func:`find_dice` finds each die as a silhouette of one colour and reads its top face from
the silhouette's shape (a hexagon for a cube seen from above, or a 4-gon split by
shading). Bad input never raises: it gives ``[]``.

:class:`DiceConfig` holds its settings (key ``dice``); a setting out of range raises
:class:`~cell.core.errors.ConfigError` naming the key.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Annotated, Any

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import Field, field_validator

from cell.core.types import DiceDetection, FloatArray, Image, MarkerDetection
from cell.vision.image import ImageError, above, check_image, hull_to_quad, signed_area
from cell.vision.settings import Settings

__all__ = ["DEFAULT_DICE_HUES", "DiceConfig", "find_dice"]

# How far a blob's boundary pixel centres sit inside its true edge, px (see _refine_polygon).
_EDGE_OFFSET = 0.5
# A silhouette's column extent this far (px) from the fitted hexagon is an outlier.
_OUTLINE_TRIM_PX = 1.5
# The cube fit's elevations (deg): up to this high a die shows its side faces tall.
_CUBE_MAX_ELEVATION_DEG = 55.0
# ... and the highest it answers for (deg): above, the hexagon and shading paths read the
# top face better (at 60° the cube fit's centres were 1.1 px off in the median, theirs 0.5).
_CUBE_ACCEPT_ELEVATION_DEG = 40.0
# The cube fit's largest RMS residual (px, truncated): a worse fit is left to the others.
_CUBE_FIT_RMS_PX = 0.8
# The cost (px² of outline residual) per px² between a fitted cube's near vertical edge and
# where the side faces' shadings meet.
_NEAR_WEIGHT = 16.0
# A blob whose uppermost shading level holds more than this fraction of it is seen from
# high up, and left to the hexagon and shading paths.
_HIGH_VIEW_TOP_FRACTION = 0.5
# Grey levels (of 255) within which a blob's pixels belong to its most common level.
_SPLIT_LEVEL = 6


# Hue ranges on OpenCV's 0..180 scale.
DEFAULT_DICE_HUES: tuple[tuple[str, float, float], ...] = (
    ("red", 170.0, 8.0),
    ("orange", 8.0, 20.0),
    ("yellow", 20.0, 35.0),
    ("green", 35.0, 85.0),
    ("cyan", 85.0, 100.0),
    ("blue", 100.0, 130.0),
    ("magenta", 130.0, 170.0),
)


Hue = Annotated[float, Field(ge=0.0, le=180.0)]


class DiceConfig(Settings):
    """Settings of :func:`find_dice` (key ``dice``).

    Attributes:
        hues: (colour name, hue from, hue to) on OpenCV's 0..180 hue scale; a range may wrap
            through 0 (from > to), as red does.
        saturation_min: HSV saturation (0..255) a die's pixels must exceed.
        value_min: HSV value (0..255) a die's pixels must exceed.
        area_px: (min, max) silhouette area of one die, px².
        solidity_min: the silhouette must fill this fraction of its convex hull.
    """

    section = "dice"

    hues: tuple[tuple[str, Hue, Hue], ...] = Field(
        DEFAULT_DICE_HUES, description="(colour, hue from, hue to), OpenCV's 0..180 scale"
    )
    saturation_min: int = Field(160, ge=0, lt=255, description="HSV saturation a die exceeds")
    value_min: int = Field(40, ge=0, lt=255, description="HSV value a die exceeds")
    area_px: tuple[float, float] = Field(
        (40.0, 6000.0), description="(min, max) silhouette area, px²"
    )
    solidity_min: float = Field(
        0.85, gt=0.0, le=1.0, description="the silhouette fills this much of its hull"
    )

    @field_validator("area_px")
    @classmethod
    def _area(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not 0.0 < v[0] < v[1]:
            raise ValueError("must be (min, max) with 0 < min < max")
        return v


def find_dice(
    image: object,
    config: DiceConfig | None = None,
    *,
    exclude: Sequence[MarkerDetection] = (),
) -> list[DiceDetection]:
    """Coloured dice in a BGR image, with the corners of each visible top face.

    Each die is a silhouette of one colour (hue range, enough saturation and value). Its top
    face is found from the silhouette's shape: a cube seen from above shows a hexagon, whose
    three upper vertices are corners of the top face and whose fourth, hidden corner closes
    the parallelogram. When the silhouette is a 4-gon (one side face squarely in view, or
    the top face alone), the top face is the upper part that differs in shading, or the whole
    4-gon when it does not. Blobs containing a point of an ``exclude``-d marker detection
    are skipped (the marker's blue plate is not a die).

    Returns:
        Dice sorted by centre x, each with ``color``, ``center`` (the top face's centre, px),
        ``corners`` (4×2 px, clockwise on screen from the corner nearest the image's
        upper-left) and ``area_px`` (silhouette area). Bad input gives ``[]``.
    """
    cfg = config or DiceConfig()
    try:
        img = check_image(image)
    except ImageError:
        return []
    try:
        return _find_dice(img, cfg, exclude)
    except cv2.error:
        return []


def _find_dice(
    img: Image, cfg: DiceConfig, exclude: Sequence[MarkerDetection]
) -> list[DiceDetection]:
    smooth = cv2.GaussianBlur(img, (3, 3), 0)
    hsv = cv2.cvtColor(smooth, cv2.COLOR_BGR2HSV)
    hue, sat, val = cv2.split(hsv)
    colored = cv2.bitwise_and(above(sat, cfg.saturation_min), above(val, cfg.value_min))
    # Shading levels come from the unsmoothed value (max of B, G, R): a top face seen at a
    # low angle may be only a few pixels tall.
    # (OpenCV's per-channel max: the same as np.max(img, axis=2), 25 times faster)
    b, g, r = cv2.split(img)
    raw_val = np.asarray(cv2.max(cv2.max(b, g), r), dtype=np.uint8)
    marker_pts = [np.asarray(d.points, dtype=np.float64) for d in exclude]
    out: list[DiceDetection] = []
    for name, h0, h1 in cfg.hues:
        if h0 <= h1:
            in_hue = cv2.inRange(hue, np.array([h0]), np.array([h1]))
        else:
            in_hue = cv2.bitwise_or(
                cv2.inRange(hue, np.array([h0]), np.array([180.0])),
                cv2.inRange(hue, np.array([0.0]), np.array([h1])),
            )
        mask = cv2.bitwise_and(in_hue, colored)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        pieces: list[tuple[NDArray[Any], bool]] = [(c, False) for c in contours]
        while pieces:
            c, split = pieces.pop()
            if any(
                cv2.pointPolygonTest(c, (float(p[0]), float(p[1])), False) >= 0
                for pts in marker_pts
                for p in pts
            ):
                continue
            area = cv2.contourArea(c)
            hull = cv2.convexHull(c)
            hull_area = cv2.contourArea(hull)
            if area > cfg.area_px[1] and not split:
                # a die against something of its colour (the arm's orange)
                pieces.extend((p, True) for p in _split_off(c, raw_val, cfg.area_px[0]))
                continue
            if area > cfg.area_px[1] or (hull_area > 0 and area / hull_area < cfg.solidity_min):
                continue
            if area < cfg.area_px[0] or hull_area <= 0:
                continue
            found = _top_from_sides(c, raw_val) if split else _top_face(c, raw_val)
            if found is None:
                continue
            top, edge = found
            top = _order_from_upper_left(top)
            centre = _diagonal_intersection(top)
            out.append(
                DiceDetection(
                    color=name,
                    center=centre,
                    corners=top,
                    area_px=float(area),
                    edge=edge if edge is not None else _vertical_edge(c, top),
                    centroid=_centroid(c),
                )
            )
    out.sort(key=lambda d: float(d.center[0]))
    return out


def _split_off(
    contour: NDArray[Any], val: NDArray[np.uint8], min_area: float
) -> list[NDArray[Any]]:
    """The pieces of a blob too large or too ragged to be one die, with its most common
    grey level taken out: a die seen against the arm (both orange, 2° above the marker)
    is one blob with the arm's face, which the renderer shades flat. Only pieces of at
    least ``min_area`` px² that show two shading levels (a top and a side face) are kept,
    and only the cube fit (:func:`_top_from_sides`) reads them."""
    x, y, w, h = cv2.boundingRect(contour)
    blob = np.zeros((h, w), np.uint8)
    cv2.drawContours(blob, [contour - [x, y]], -1, 1, thickness=cv2.FILLED)
    v = val[y : y + h, x : x + w]
    counts = np.bincount(v[blob > 0], minlength=256)
    mode = int(np.argmax(counts))
    rest = ((blob > 0) & (np.abs(v.astype(np.int16) - mode) > _SPLIT_LEVEL)).astype(np.uint8)
    cs, _ = cv2.findContours(rest, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = []
    for c in cs:
        if cv2.contourArea(c) < min_area:
            continue
        piece = np.zeros_like(rest)
        cv2.drawContours(piece, [c], -1, 1, thickness=cv2.FILLED)
        if len(_shading_levels(v[piece > 0].astype(np.float64))) >= 2:
            out.append(c + np.array([x, y]))
    return out


def _top_face(
    contour: NDArray[Any], val: NDArray[np.uint8]
) -> tuple[FloatArray, FloatArray | None] | None:
    """The top face's 4 corners (px) from a die's silhouette, and the image of its vertical
    edge when the silhouette is a cube's hexagon (else None), or ``None``."""
    sides = _top_from_sides(contour, val)
    if sides is not None:
        return sides
    pts = contour.reshape(-1, 2).astype(np.float64)
    hull = cv2.convexHull(contour)
    peri = cv2.arcLength(hull, True)
    for eps in (0.02, 0.03, 0.045, 0.06, 0.08):
        approx = cv2.approxPolyDP(hull, eps * peri, True).reshape(-1, 2).astype(np.float64)
        if len(approx) <= 6:
            if len(approx) == 6:
                hexagon = _refine_polygon(pts, approx)
                if _is_cube_hexagon(hexagon):
                    return _top_from_hexagon(hexagon), _hexagon_edge(hexagon)
            break
    quad = hull_to_quad(hull)
    if quad is None:
        return None
    top = _upper_face(contour, val)
    if top is None:
        return _refine_polygon(pts, quad), None  # one uniformly lit face: the top face alone
    top_hull = cv2.convexHull(top)
    top_quad = hull_to_quad(top_hull)
    if top_quad is None:
        return None
    return _refine_polygon(top.reshape(-1, 2).astype(np.float64), top_quad), None


def _centroid(contour: NDArray[Any]) -> FloatArray | None:
    """The silhouette's area centroid (px), or None for a degenerate contour."""
    m = cv2.moments(contour)
    if m["m00"] <= 0:
        return None
    return np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])


def _vertical_edge(contour: NDArray[Any], top: FloatArray) -> FloatArray | None:
    """The image of a vertical edge (px): from the lowest top-face corner to the lowest
    silhouette point, which is the bottom corner under it for a cube seen from above."""
    pts = contour.reshape(-1, 2).astype(np.float64)
    low = top[int(np.argmax(top[:, 1]))]
    bottom = pts[pts[:, 1] >= pts[:, 1].max() - 0.5]
    # the bottom corner, of the lowest pixels the one nearest below the top corner
    foot = bottom[int(np.argmin(np.abs(bottom[:, 0] - low[0])))] + np.array([0.0, _EDGE_OFFSET])
    edge: FloatArray = foot - low
    if edge[1] < 1.0:
        return None  # no side face in view: the die is seen from straight above
    return edge


def _is_cube_hexagon(hexagon: FloatArray) -> bool:
    """A parallel-projected cube's hexagon has three pairs of parallel, equal opposite sides."""
    edges = np.roll(hexagon, -1, axis=0) - hexagon
    lengths = np.linalg.norm(edges, axis=1)
    if lengths.min() <= 0:
        return False
    for i in range(3):
        a, b = edges[i], edges[i + 3]
        if float(a @ b) > -0.9 * lengths[i] * lengths[i + 3]:  # opposite edges antiparallel
            return False
        if not 0.6 < lengths[i] / lengths[i + 3] < 1.0 / 0.6:
            return False
    return True


def _hexagon_edge(hexagon: FloatArray) -> FloatArray:
    """The vertical edge (px, downwards) of a cube's hexagon: the mean of its two sides
    that run down from the top face's side corners (sub-pixel, from the refined sides)."""
    y = hexagon[:, 1]
    i = int(np.argmin(np.roll(y, 1) + y + np.roll(y, -1)))  # the far top corner
    right = hexagon[(i + 2) % 6] - hexagon[(i + 1) % 6]
    left = hexagon[(i - 2) % 6] - hexagon[(i - 1) % 6]
    out: FloatArray = 0.5 * (right + left)
    return out


def _top_from_hexagon(hexagon: FloatArray) -> FloatArray:
    # The top face shows three silhouette corners, consecutive and the highest in the image
    # (smallest y); the near top corner, hidden inside the silhouette, closes the
    # parallelogram they start.
    y = hexagon[:, 1]
    i = int(np.argmin(np.roll(y, 1) + y + np.roll(y, -1)))
    far = hexagon[i]
    left = hexagon[(i - 1) % 6]
    right = hexagon[(i + 1) % 6]
    near = left + right - far
    return np.array([far, right, near, left])


def _shading_levels(vals: FloatArray) -> list[float]:
    """Up to three shading levels (grey levels, ascending) of a silhouette's values: 1-D
    k-means from the 10th, 50th and 90th percentiles, levels closer than 15 merged."""
    centres = np.percentile(vals, [10.0, 50.0, 90.0])
    for _ in range(12):
        label = np.argmin(np.abs(vals[:, None] - centres[None, :]), axis=1)
        centres = np.array(
            [vals[label == k].mean() if np.any(label == k) else centres[k] for k in range(3)]
        )
    levels: list[float] = []
    for c in np.sort(centres):
        if not levels or c - levels[-1] >= 15.0:
            levels.append(float(c))
    return levels


def _cube_fit(
    xs: FloatArray,
    top_y: FloatArray,
    bottom_y: FloatArray,
    left: float,
    right: float,
    near_x: float | None = None,
) -> tuple[FloatArray, FloatArray] | None:
    """The top face (4×2 px) and vertical edge (2,) px of the cube whose silhouette best
    fits a blob's column extents, or None.

    Weak perspective, no roll: a top-face corner at angle φ on the face's circumcircle
    (radius r) is seen at (r·cos φ, −r·sin ε·sin φ) from the face's centre, ε the line of
    sight's elevation, the corners at φ = ψ + 45° + k·90°; the vertical edge is √2·r·cos ε
    long. The silhouette's upper boundary runs through the leftmost, the far and the
    rightmost corner, its lower boundary through the leftmost, near and rightmost ones one
    edge lower. The blob's width fixes r and the centre's x for each yaw ψ; its height
    (least squares) the centre's y; ψ (1°, then 0.25° steps) and ε (1° steps, up to
    :data:`_CUBE_MAX_ELEVATION_DEG`) are searched; a fit worse than :data:`_CUBE_FIT_RMS_PX`,
    or one higher than :data:`_CUBE_ACCEPT_ELEVATION_DEG`, gives None.
    The candidates are compared by the squared residual truncated at
    :data:`_OUTLINE_TRIM_PX` (the end column of a blob can be a sliver of antialiased
    pixels, 10 px off the corner's height). ``near_x``: where the side faces' shadings
    meet (px), the near vertical edge's x where known; a candidate pays
    :data:`_NEAR_WEIGHT` per px² it puts that edge elsewhere (seen low, the outline's
    bends are a pixel deep, and only the shading tells the near edge's side)."""
    w = right - left
    if w <= 0:
        return None
    y = np.concatenate([top_y, bottom_y])
    eps = np.radians(np.arange(0.0, _CUBE_MAX_ELEVATION_DEG + 0.5, 1.0))[:, None]  # (m, 1)
    se, ce = np.sin(eps), np.cos(eps)
    best: tuple[float, float, int, float] | None = None  # (cost, psi, eps index, cy)

    def search(psis: FloatArray) -> None:
        nonlocal best
        for psi in psis:
            phi = psi + math.pi / 4 + (math.pi / 2) * np.arange(4)
            u, v = np.cos(phi), -np.sin(phi)
            order = np.argsort(u)
            a, b, c, d = order
            far, near = (b, c) if v[b] < v[c] else (c, b)
            r = w / (u[d] - u[a])
            px = left + r * (u - u[a])  # the corners' x, px
            up = np.interp(xs, px[[a, far, d]], v[[a, far, d]]) * r  # × sin ε
            low = np.interp(xs, px[[a, near, d]], v[[a, near, d]]) * r
            model = np.concatenate(
                [se * up[None, :], se * low[None, :] + math.sqrt(2.0) * r * ce], axis=1
            )  # (m, 2n), the centre's y left out
            res = y[None, :] - model
            cy = np.median(res, axis=1, keepdims=True)
            err = np.minimum((res - cy) ** 2, _OUTLINE_TRIM_PX**2).sum(axis=1)
            if near_x is not None:
                err = err + _NEAR_WEIGHT * (float(px[near]) - near_x) ** 2
            k = int(np.argmin(err))
            if best is None or float(err[k]) < best[0]:
                best = (float(err[k]), float(psi), k, float(cy[k, 0]))

    search(np.radians(np.arange(-44.5, 45.0, 1.0)))
    assert best is not None
    search(best[1] + np.radians(np.arange(-0.75, 0.8, 0.25)))
    cost, psi, k, cy = best
    if cost / len(y) > _CUBE_FIT_RMS_PX**2:
        return None  # not a cube's outline seen from this low: seen from above, or occluded
    if math.degrees(float(eps[k, 0])) > _CUBE_ACCEPT_ELEVATION_DEG:
        return None  # seen from higher up, the top face's own corners are the better read
    phi = psi + math.pi / 4 + (math.pi / 2) * np.arange(4)
    u, v = np.cos(phi), -np.sin(phi)
    r = w / (u.max() - u.min())
    sin_e, cos_e = float(se[k, 0]), float(ce[k, 0])
    corners = np.column_stack([left + r * (u - u.min()), cy + r * sin_e * v])
    edge = np.array([0.0, math.sqrt(2.0) * r * cos_e])
    if edge[1] < 1.0:
        return None
    return corners, edge


def _top_from_sides(
    contour: NDArray[Any], val: NDArray[np.uint8]
) -> tuple[FloatArray, FloatArray] | None:
    """The top face's corners (4×2 px) and the vertical edge (2,) px of a cube's silhouette
    from its outline (:func:`_cube_fit`) and where its side faces meet
    (:func:`_sides_meet`), or None: the top face's own shading is not needed, so a die
    seen low, whose top face is a sliver, is read as well as one seen from higher up.

    The silhouette's left and right sides are the images of two vertical edges, and its
    lowest point the foot of the third: the x positions of the top face's corners. The
    side faces are the die's height tall at any elevation, where the top face's own
    corners, 2 px tall at 10° (a camera 2° above the marker), and its shading, merged with
    a side face's, gave yaws up to 45° off.
    """
    bx, by, w, h = cv2.boundingRect(contour)
    if w < 5 or h < 5:
        return None
    blob = np.zeros((h, w), np.uint8)
    cv2.drawContours(blob, [contour - [bx, by]], -1, 1, thickness=cv2.FILLED)
    inside = blob > 0
    if not inside.any(axis=0).all():
        return None
    xs = bx + np.arange(w, dtype=np.float64)  # column centres, image px
    top_y = by + np.argmax(inside, axis=0) - 0.5  # the boundary's pixel edges
    bottom_y = by + (h - 1 - np.argmax(inside[::-1], axis=0)) + 0.5
    crop = val[by : by + h, bx : bx + w]
    if _top_fraction(inside, crop) > _HIGH_VIEW_TOP_FRACTION:
        return None  # the top face is most of the silhouette: seen from high up
    near_x = _sides_meet(inside, crop, bx)
    return _cube_fit(xs, top_y, bottom_y, bx - 0.5, bx + w - 0.5, near_x)


def _top_fraction(inside: NDArray[np.bool_], val: NDArray[np.uint8]) -> float:
    """The fraction of a blob's pixels in its uppermost shading level (the top face's),
    0 for a blob of one level. A cube seen at 45° shows its top face as 45 % of its
    silhouette, at 60° as 60 %; seen low, a sliver."""
    v = val.astype(np.float64)
    levels = np.asarray(_shading_levels(v[inside]))
    if len(levels) < 2:
        return 0.0
    face = np.argmin(np.abs(v[..., None] - levels[None, None, :]), axis=2)
    rows = [np.nonzero((face == k) & inside)[0] for k in range(len(levels))]
    top = int(np.argmin([r.mean() if len(r) else math.inf for r in rows]))
    return len(rows[top]) / max(int(inside.sum()), 1)


def _sides_meet(inside: NDArray[np.bool_], val: NDArray[np.uint8], bx: int) -> float | None:
    """Where a die's two side faces meet (image x, px): in the blob's rows below its top
    face, the left edge plus the count of the left side face's pixels (median over rows);
    None where the blob shows fewer than three shading levels (top and two sides)."""
    v = val.astype(np.float64)
    levels = np.asarray(_shading_levels(v[inside]))
    if len(levels) < 3:
        return None
    face = np.argmin(np.abs(v[..., None] - levels[None, None, :]), axis=2)
    mean_row = [float(np.nonzero((face == k) & inside)[0].mean()) for k in range(3)]
    top = int(np.argmin(mean_row))
    sides = [k for k in range(3) if k != top]
    cols = [float(np.nonzero((face == k) & inside)[1].mean()) for k in sides]
    first = sides[int(np.argmin(cols))]
    meets = []
    for r in range(inside.shape[0]):
        row = inside[r]
        j = np.nonzero(row)[0]
        if len(j) < 3 or np.any(face[r][row] == top):
            continue
        meets.append(bx + float(j[0]) - 0.5 + float(np.sum(face[r][row] == first)))
    return float(np.median(meets)) if len(meets) >= 2 else None


def _upper_face(contour: NDArray[Any], val: NDArray[np.uint8]) -> NDArray[Any] | None:
    """The contour of the topmost of several differently lit faces in a silhouette, or None.

    The silhouette's HSV values are clustered into up to three shading levels (1-D k-means;
    levels closer than 15 grey levels merge). Each level's largest piece is a face, and the
    face whose centre lies highest in the image is the top face. One level means one face.
    """
    x, y, w, h = cv2.boundingRect(contour)
    blob = np.zeros((h, w), np.uint8)
    cv2.drawContours(blob, [contour - [x, y]], -1, 1, thickness=cv2.FILLED)
    v = val[y : y + h, x : x + w].astype(np.float64)
    vals = v[blob > 0]
    if vals.size < 16:
        return None
    levels = _shading_levels(vals)
    if len(levels) < 2:
        return None
    lv = np.asarray(levels)
    face = np.argmin(np.abs(v[..., None] - lv[None, None, :]), axis=2)
    pieces = []
    for k in range(len(levels)):
        cls = ((face == k) & (blob > 0)).astype(np.uint8)
        cs, _ = cv2.findContours(cls, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not cs:
            continue
        big = max(cs, key=cv2.contourArea)
        m = cv2.moments(big)
        if m["m00"] < 0.05 * vals.size:
            continue
        pieces.append((m["m01"] / m["m00"], big))
    if len(pieces) < 2:
        return None
    upper: NDArray[Any] = min(pieces, key=lambda p: p[0])[1] + [x, y]
    return upper


def _refine_polygon(pts: FloatArray, poly: FloatArray) -> FloatArray:
    """Sub-pixel corners: a line fitted to each side's contour points, lines intersected.

    ``pts`` are the blob's boundary pixel centres, on average half a pixel inside its true
    edge, so each fitted line is moved out by 0.5 px. A side with too few points keeps its
    polygon edge.
    """
    n = len(poly)
    centre = poly.mean(axis=0)
    lines = []
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        edge = b - a
        length = float(np.hypot(edge[0], edge[1]))
        if length <= 0.0:
            return poly
        t = edge / length
        normal = np.array([t[1], -t[0]])
        if normal @ (a - centre) < 0:
            normal = -normal  # outward
        rel = pts - a
        along = rel @ t
        across = rel @ normal
        sel = (
            (along > 0.2 * length)
            & (along < 0.8 * length)
            & (np.abs(across) < max(1.5, 0.1 * length))
        )
        if int(sel.sum()) >= 3:
            q = pts[sel]
            mean = q.mean(axis=0)
            _, _, vt = np.linalg.svd(q - mean)
            direction = vt[0]
            nrm = np.array([direction[1], -direction[0]])
            if nrm @ normal < 0:
                nrm = -nrm
            lines.append((nrm, float(nrm @ mean) + _EDGE_OFFSET))
        else:
            lines.append((normal, float(normal @ a)))
    out = poly.copy()
    for i in range(n):
        (n1, c1), (n2, c2) = lines[i - 1], lines[i]
        m = np.array([n1, n2])
        if abs(np.linalg.det(m)) > 0.2:  # sides meeting at more than ~12°
            corner = np.linalg.solve(m, np.array([c1, c2]))
            if np.linalg.norm(corner - poly[i]) < 3.0:
                out[i] = corner
    return out


def _order_from_upper_left(pts: FloatArray) -> FloatArray:
    pts = np.asarray(pts, dtype=np.float64)
    if signed_area(pts) < 0:
        pts = pts[::-1]
    k = int(np.argmin(pts[:, 0] + pts[:, 1]))
    out: FloatArray = np.roll(pts, -k, axis=0)
    return out


def _diagonal_intersection(q: FloatArray) -> FloatArray:
    d1 = q[2] - q[0]
    d2 = q[3] - q[1]
    m = np.array([d1, -d2]).T
    if abs(np.linalg.det(m)) < 1e-9:
        out: FloatArray = q.mean(axis=0)
        return out
    t = np.linalg.solve(m, q[1] - q[0])
    res: FloatArray = q[0] + t[0] * d1
    return res
