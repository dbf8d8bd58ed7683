"""The marker tracker (thesis §3.7): an image in, four sub-pixel dot centres out.

The marker is a blue trapezoid with four red dots near its corners. One frame goes through:

1. **Where to look.** With a previous detection, a region of interest (ROI) around it, at
   full resolution. Otherwise the whole image: if it is wider than ``segment_max_width``,
   on the first pyramid level that is not (§3.7.1; ``pyramid``: a 2×2 mean pyramid by
   default, or OpenCV's 5×5 Gaussian one, 6× slower at 640×480 and no better here), whose
   blue regions of plausible size that reduce to convex 4-gons are the candidates; a
   smaller image is segmented at full size directly.
2. **Blue segmentation** (§3.7.2) by chroma, not brightness: a pixel is blue when
   ``B − max(G, R)`` exceeds ``blue_chroma_min · B`` (a ratio, so it does not move when the
   light changes) and ``blue_level_min`` grey levels (so dark noise never counts).
3. **Contours and 4-gons** (§3.7.3–3.7.4), at full resolution: the outer contour of the
   candidate's blue region; its convex hull reduced to four vertices, which the contour
   must fill (solidity), gives the trapezoid's 4-gon.
4. **Red dots on the plate** (§3.7.5–3.7.6), on the raw image: the plate is the blue
   region with its holes filled; the redness score ``R − B`` over it is split by Otsu's
   threshold, its connected components are the dot candidates, and each centre is a
   weighted centroid over the component grown by ``dot_mask_grow_px``, with
   weight = score − the plate's median score (the blue level). That weight is linear in
   each pixel's red area coverage, so anti-aliased edge pixels count by exactly their
   share and the blue does not pull the centre.
5. **Order.** The dots are put in clockwise order in the image, then the cyclic rotation that
   best fits the marker's dot layout (``marker_dots``) under an affine map is taken. An
   affine map keeps parallel sides parallel and keeps their length ratio, so only the
   rotation that puts the long parallel side on top fits; the order is the marker's, not the
   image's, and does not swap while the tool turns. When the fit does not decide (extreme
   tilt), continuity with the previous detection does; when neither does, no detection.
   Four dots that fit no rotation well (``shape_tolerance``) are not the marker.

The contract order (shared with the simulator): seen from the front of the marker with the
long parallel side of the trapezoid on top, index 0 is upper-left, 1 upper-right,
2 lower-right, 3 lower-left. Pixel coordinates follow OpenCV: x right, y down, integer values
at pixel centres.

:class:`MarkerFilter` is the per-camera stage after the tracker (§3.7.7): outlier rejection,
an affine-consistency check and exponential averaging. :func:`find_dice` finds coloured dice
and the corners of their top faces for teach-by-showing.

Bad input never raises from :meth:`MarkerTracker.detect` or :func:`find_dice`: ``None``, an
empty array, a wrong dtype or channel count, or NaNs give "not found" (``None`` or ``[]``),
and ``MarkerTracker.last_failure`` says why. :func:`check_image` is the strict form that
raises :class:`ImageError` (a ``ValueError``) with that sentence.

Errors::

    ValueError
     └── ImageError       an input that is not an H×W×3 BGR uint8 image
    CellError
     └── ConfigError      a tracker, filter or dice setting out of range (key named)
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from cell.core import lie
from cell.core.errors import ConfigError
from cell.core.types import DiceDetection, FloatArray, Image, MarkerDetection

__all__ = [
    "MARKER_DOTS_MM",
    "DiceConfig",
    "DotOrder",
    "FilterConfig",
    "FilterStatus",
    "ImageError",
    "MarkerFilter",
    "MarkerTracker",
    "TrackerConfig",
    "TrackerStats",
    "alpha_lower_bound",
    "check_image",
    "find_dice",
    "order_dots",
]

# Nominal centres of the four dots on the marker plate, mm, x right and y down with the long
# side on top, in the contract order: the simulated cell's marker (a 120/80 × 75 mm
# trapezoid, 14 mm dots ringed by 5 mm of blue). Only the shape matters (the fit is affine).
MARKER_DOTS_MM: tuple[tuple[float, float], ...] = (
    (-44.38, -25.5),
    (44.38, -25.5),
    (30.78, 25.5),
    (-30.78, 25.5),
)

_MIN_IMAGE_SIDE = 8
# Epsilons (fractions of the hull perimeter) tried in turn to reduce a hull to 4 vertices.
_APPROX_EPS = (0.02, 0.04, 0.06, 0.08, 0.11)
_ERODE_KERNEL = np.ones((3, 3), np.uint8)
# How far a blob's boundary pixel centres sit inside its true edge, px (see _refine_polygon).
_EDGE_OFFSET = 0.5
# _ROLLS[k] lists a cyclic order of four starting at its k-th element.
_ROLLS = (np.arange(4)[None, :] + np.arange(4)[:, None]) % 4


class ImageError(ValueError):
    """An input that is not an H×W×3 BGR uint8 image; the message says what is wrong."""


def _check(ok: bool, key: str, value: object, why: str) -> None:
    if not ok:
        raise ConfigError(f"{key}: {why} (got {value!r})", key=key, value=repr(value))


def _from_mapping(cls: type[Any], section: str, data: Mapping[str, Any]) -> Any:
    known = {f.name for f in fields(cls)}
    for key in data:
        if key not in known:
            raise ConfigError(
                f"{section}.{key}: unknown setting; known: {', '.join(sorted(known))}",
                key=f"{section}.{key}",
            )
    return cls(**dict(data))


@dataclass(frozen=True)
class TrackerConfig:
    """Settings of :class:`MarkerTracker`. The defaults suit 320×240 to 1280×960 frames.

    Attributes:
        blue_chroma_min: a pixel is blue when ``B − max(G, R) > blue_chroma_min · B``
            (dimensionless, 0..1; a ratio, so brightness changes do not move it).
        blue_level_min: ... and ``B − max(G, R)`` exceeds this many grey levels (0..255),
            which keeps dark, noisy pixels out.
        segment_max_width: a full-frame search finds its candidates on the first pyramid
            level at most this many pixels wide (640 → level 1; 320 → full size).
        pyramid: ``"mean"`` (2×2 averages, ``cv2.resize`` INTER_AREA) or ``"gaussian"``
            (``cv2.pyrDown``, the thesis's §3.7.1).
        marker_area_min_px: smallest trapezoid area, in full-resolution px².
        marker_area_max_fraction: largest trapezoid area, as a fraction of the image.
        solidity_min: the blue contour must fill at least this fraction of its 4-gon.
        dot_area_min_px: a red component smaller than this (px²) is noise, not a dot.
        dot_area_fraction: (min, max) area of one dot relative to the trapezoid's area.
        dot_area_spread_max: largest dot area over the smallest, among the four.
        dot_contrast_min: the dots' redness above the blue, ``(R − B)_dot − (R − B)_blue``,
            must reach this fraction of the blue level ``B`` (dimensionless).
        dot_mask_grow_px: the centroid window is a dot's component grown by this many px, so
            that partially covered edge pixels are counted.
        marker_dots: the dots' layout on the marker (any unit, 4×2, contract order).
        shape_tolerance: largest RMS residual of the affine fit of ``marker_dots`` to the
            dots, as a fraction of the marker's size (square root of the dots' 4-gon area).
        order_gap: the best and second-best cyclic orders must differ in residual by this
            fraction of the size for the geometry alone to decide the order.
        roi_tracking: search around the previous detection first.
        roi_margin: ROI margin around the previous trapezoid, as a fraction of its size...
        roi_margin_px: ... plus this many px.
    """

    blue_chroma_min: float = 0.25
    blue_level_min: int = 20
    segment_max_width: int = 320
    pyramid: Literal["mean", "gaussian"] = "mean"
    marker_area_min_px: float = 100.0
    marker_area_max_fraction: float = 0.5
    solidity_min: float = 0.8
    dot_area_min_px: float = 1.0
    dot_area_fraction: tuple[float, float] = (0.002, 0.08)
    dot_area_spread_max: float = 4.0
    dot_contrast_min: float = 0.3
    dot_mask_grow_px: int = 1
    marker_dots: tuple[tuple[float, float], ...] = MARKER_DOTS_MM
    shape_tolerance: float = 0.05
    order_gap: float = 0.03
    roi_tracking: bool = True
    roi_margin: float = 0.4
    roi_margin_px: int = 12

    def __post_init__(self) -> None:
        s = "tracker."
        _check(
            0.0 < self.blue_chroma_min < 1.0,
            s + "blue_chroma_min",
            self.blue_chroma_min,
            "must lie in (0, 1)",
        )
        _check(
            0 <= self.blue_level_min < 255,
            s + "blue_level_min",
            self.blue_level_min,
            "must lie in [0, 255)",
        )
        _check(
            self.segment_max_width >= 64,
            s + "segment_max_width",
            self.segment_max_width,
            "must be at least 64 px",
        )
        _check(
            self.pyramid in ("mean", "gaussian"),
            s + "pyramid",
            self.pyramid,
            "must be 'mean' or 'gaussian'",
        )
        _check(
            self.marker_area_min_px > 0,
            s + "marker_area_min_px",
            self.marker_area_min_px,
            "must be positive",
        )
        _check(
            0.0 < self.marker_area_max_fraction <= 1.0,
            s + "marker_area_max_fraction",
            self.marker_area_max_fraction,
            "must lie in (0, 1]",
        )
        _check(
            0.0 < self.solidity_min <= 1.0,
            s + "solidity_min",
            self.solidity_min,
            "must lie in (0, 1]",
        )
        _check(
            self.dot_area_min_px >= 1.0,
            s + "dot_area_min_px",
            self.dot_area_min_px,
            "must be at least 1 px²",
        )
        lo_hi = self.dot_area_fraction
        _check(
            len(lo_hi) == 2 and 0.0 < lo_hi[0] < lo_hi[1] < 1.0,
            s + "dot_area_fraction",
            lo_hi,
            "must be (min, max) with 0 < min < max < 1",
        )
        _check(
            self.dot_area_spread_max >= 1.0,
            s + "dot_area_spread_max",
            self.dot_area_spread_max,
            "must be at least 1",
        )
        _check(
            self.dot_contrast_min > 0.0,
            s + "dot_contrast_min",
            self.dot_contrast_min,
            "must be positive",
        )
        _check(
            0 <= self.dot_mask_grow_px <= 4,
            s + "dot_mask_grow_px",
            self.dot_mask_grow_px,
            "must lie in [0, 4]",
        )
        _check(
            0.0 < self.shape_tolerance < 0.5,
            s + "shape_tolerance",
            self.shape_tolerance,
            "must lie in (0, 0.5)",
        )
        _check(0.0 < self.order_gap < 0.5, s + "order_gap", self.order_gap, "must lie in (0, 0.5)")
        _check(self.roi_margin >= 0.0, s + "roi_margin", self.roi_margin, "must be >= 0")
        _check(self.roi_margin_px >= 0, s + "roi_margin_px", self.roi_margin_px, "must be >= 0")
        dots = np.asarray(self.marker_dots, dtype=np.float64)
        _check(
            dots.shape == (4, 2) and bool(np.all(np.isfinite(dots))),
            s + "marker_dots",
            self.marker_dots,
            "must be four finite (x, y) pairs",
        )
        _check(
            _signed_area(dots) > 0.0,
            s + "marker_dots",
            self.marker_dots,
            "must run clockwise (x right, y down) from the upper-left dot",
        )
        top = float(np.linalg.norm(dots[1] - dots[0]))
        bottom = float(np.linalg.norm(dots[2] - dots[3]))
        _check(
            top > 1.05 * bottom,
            s + "marker_dots",
            self.marker_dots,
            "the upper pair of dots must lie wider apart than the lower pair",
        )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> TrackerConfig:
        """Build from a plain mapping (a YAML section); unknown keys raise ConfigError."""
        cfg: TrackerConfig = _from_mapping(cls, "tracker", data)
        return cfg


@dataclass
class TrackerStats:
    """Counters of one tracker since its creation (frames, not seconds)."""

    frames: int = 0
    detections: int = 0
    roi_detections: int = 0
    full_searches: int = 0
    bad_input: int = 0
    errors: int = 0
    order_by_continuity: int = 0


@dataclass(frozen=True)
class _Quad:
    corners: FloatArray  # 4×2 full-resolution px, clockwise
    area: float  # full-resolution px²
    contour: FloatArray  # the blue outline it approximates, full-resolution px

    def fit_px(self) -> float:
        """RMS distance of the blue outline's vertices from the 4-gon, px."""
        return _rms_distance_to_polygon(self.contour, self.corners)


@dataclass(frozen=True)
class _Found:
    points: FloatArray
    areas: FloatArray
    quad: _Quad
    rms_px: float
    by_continuity: bool


def check_image(image: object) -> Image:
    """Return ``image`` as a C-contiguous H×W×3 BGR uint8 array, or raise :class:`ImageError`.

    The message names the problem: ``None``, not an array, empty, NaNs, the wrong dtype,
    the wrong number of channels, or smaller than 8×8 px.
    """
    if image is None:
        raise ImageError("no image: got None")
    if not isinstance(image, np.ndarray):
        raise ImageError(f"an image must be a numpy array, got {type(image).__name__}")
    if image.size == 0:
        raise ImageError(f"empty image (shape {image.shape})")
    if image.dtype != np.uint8:
        if np.issubdtype(image.dtype, np.floating) and bool(np.isnan(image).any()):
            raise ImageError(f"the image contains NaN values (dtype {image.dtype})")
        raise ImageError(f"an image must be uint8 BGR, got dtype {image.dtype}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ImageError(f"an image must be H×W×3 (BGR), got shape {image.shape}")
    if min(image.shape[:2]) < _MIN_IMAGE_SIDE:
        raise ImageError(f"image too small: {image.shape[1]}×{image.shape[0]} px")
    out: Image = np.ascontiguousarray(image)
    return out


class MarkerTracker:
    """Finds the marker's four dots in BGR images of one camera (keeps ROI state).

    One instance per camera: it remembers the previous detection to search a region of
    interest around it first, and to keep the dot order continuous. Not thread-safe; call
    it from one thread.

    Attributes:
        config: the settings.
        stats: counters (frames, detections, ROI hits, full-frame searches, bad inputs).
        last_failure: why the last :meth:`detect` returned ``None``; ``None`` after a success.
        last_polygon: the trapezoid's 4-gon (4×2 px) of the last detection, or ``None``.
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        self.stats = TrackerStats()
        self.last_failure: str | None = None
        self.last_polygon: FloatArray | None = None
        self._prev: FloatArray | None = None
        self._prev_quad: FloatArray | None = None
        g = self.config.dot_mask_grow_px
        self._grow_kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * g + 1,) * 2)

    def reset(self) -> None:
        """Forget the previous detection (next frame: full-frame search, no continuity)."""
        self._prev = None
        self._prev_quad = None
        self.last_polygon = None

    def detect(self, image: object) -> MarkerDetection | None:
        """The marker's dots in one BGR uint8 image, or ``None`` when not found.

        Never raises for bad input: it returns ``None`` and sets :attr:`last_failure`.

        Returns:
            A detection with ``points`` (4×2 px, contract order), ``blob_areas`` (px² of the
            thresholded dots), ``polygon_fit_px`` (RMS distance of the trapezoid's
            contour vertices from its 4-gon, px) and ``affine_rms_px`` (RMS residual, px, of the
            affine fit of :attr:`TrackerConfig.marker_dots` to the points).
        """
        self.stats.frames += 1
        try:
            img = check_image(image)
        except ImageError as exc:
            self.stats.bad_input += 1
            self.reset()
            return self._fail(f"bad input: {exc}")
        try:
            found: _Found | None = None
            why = "no marker-sized blue 4-gon"
            if self.config.roi_tracking and self._prev_quad is not None:
                found, why = self._search_roi(img)
                if found is not None:
                    self.stats.roi_detections += 1
            if found is None:
                self.stats.full_searches += 1
                found, why = self._search_full(img)
        except cv2.error as exc:  # never let OpenCV take a camera thread down
            self.stats.errors += 1
            self.reset()
            return self._fail(f"OpenCV error: {exc.msg if hasattr(exc, 'msg') else exc}")
        if found is None:
            self.reset()
            return self._fail(why)
        self.stats.detections += 1
        self.stats.order_by_continuity += int(found.by_continuity)
        self._prev = found.points
        self._prev_quad = found.quad.corners
        self.last_polygon = found.quad.corners
        self.last_failure = None
        return MarkerDetection(
            points=found.points,
            blob_areas=found.areas,
            polygon_fit_px=found.quad.fit_px(),
            affine_rms_px=found.rms_px,
        )

    def _fail(self, why: str) -> MarkerDetection | None:
        self.last_failure = why
        return None

    # --- search -----------------------------------------------------------------------

    def _search_roi(self, img: Image) -> tuple[_Found | None, str]:
        """Look for the plate in a box around the previous 4-gon, at full resolution."""
        assert self._prev_quad is not None
        h, w = img.shape[:2]
        lo = self._prev_quad.min(axis=0)
        hi = self._prev_quad.max(axis=0)
        margin = self.config.roi_margin * float(np.max(hi - lo)) + self.config.roi_margin_px
        x0 = max(int(lo[0] - margin), 0)
        y0 = max(int(lo[1] - margin), 0)
        x1 = min(math.ceil(hi[0] + margin) + 1, w)
        y1 = min(math.ceil(hi[1] + margin) + 1, h)
        if x1 - x0 < _MIN_IMAGE_SIDE or y1 - y0 < _MIN_IMAGE_SIDE:
            return None, "ROI outside the image"
        area = abs(_signed_area(self._prev_quad))
        centre = self._prev_quad.mean(axis=0)
        return self._plate_dots(img, (x0, y0, x1, y1), centre, (0.4 * area, 2.5 * area), roi=True)

    def _search_full(self, img: Image) -> tuple[_Found | None, str]:
        """Candidate 4-gons on a pyramid level of the whole image, then each one's plate."""
        level = 0
        width = img.shape[1]
        while width > self.config.segment_max_width:
            width = (width + 1) // 2
            level += 1
        if level == 0:
            return self._search_full_size(img)
        small: Image = img
        for _ in range(level):
            if self.config.pyramid == "gaussian":
                small = np.asarray(cv2.pyrDown(small))
            else:
                size = ((small.shape[1] + 1) // 2, (small.shape[0] + 1) // 2)
                small = np.asarray(cv2.resize(small, size, interpolation=cv2.INTER_AREA))
        quads = self._quads(small, level, img.shape)
        if not quads:
            return None, "no marker-sized blue 4-gon"
        h, w = img.shape[:2]
        best: _Found | None = None
        why = ""
        for quad in quads:
            # The coarse 4-gon only says where to look: a little wider, at full size.
            lo = quad.corners.min(axis=0)
            hi = quad.corners.max(axis=0)
            pad = 3.0 + float(1 << level)
            box = (
                max(math.floor(lo[0] - pad), 0),
                max(math.floor(lo[1] - pad), 0),
                min(math.ceil(hi[0] + pad) + 1, w),
                min(math.ceil(hi[1] + pad) + 1, h),
            )
            area_range = (0.5 * quad.area, 2.0 * quad.area)
            found, reason = self._plate_dots(
                img, box, quad.corners.mean(axis=0), area_range, roi=False
            )
            if found is not None and (best is None or found.rms_px < best.rms_px):
                best = found
            why = why or reason
        return best, why

    def _search_full_size(self, img: Image) -> tuple[_Found | None, str]:
        """A small image: its blue regions at full size are the candidates themselves (the
        plate stage works at full size anyway, so a smoothed pass would only cost time)."""
        cfg = self.config
        contours, _ = cv2.findContours(
            self._blue_mask(img), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE
        )
        area_range = (
            cfg.marker_area_min_px,
            cfg.marker_area_max_fraction * img.shape[0] * img.shape[1],
        )
        best: _Found | None = None
        why = ""
        for c in contours:
            if not area_range[0] <= cv2.contourArea(c) <= area_range[1]:
                continue
            found, reason = self._measure(img, c, (0, 0), area_range)
            if found is not None and (best is None or found.rms_px < best.rms_px):
                best = found
            why = why or reason
        return best, why or "no marker-sized blue 4-gon"

    def _quads(self, small: Image, level: int, shape: tuple[int, ...]) -> list[_Quad]:
        """Convex 4-gons of plausible size in the blue mask of a pyramid level (§3.7.3–4)."""
        cfg = self.config
        contours, _ = cv2.findContours(
            self._blue_mask(small), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE
        )
        scale = float(1 << level)
        area_lo = cfg.marker_area_min_px / (scale * scale)
        area_hi = cfg.marker_area_max_fraction * shape[0] * shape[1] / (scale * scale)
        out: list[_Quad] = []
        # Pyramid pixel u covers full-resolution pixels s·u … s·u + s − 1.
        shift = (scale - 1.0) / 2.0
        for c in contours:
            quad = self._as_quad(c, area_lo, area_hi, coarse=True)
            if quad is not None:
                out.append(
                    _Quad(
                        corners=quad * scale + shift,
                        area=abs(_signed_area(quad)) * scale * scale,
                        contour=c.reshape(-1, 2).astype(np.float64) * scale + shift,
                    )
                )
        out.sort(key=lambda q: -q.area)
        return out

    def _as_quad(
        self, contour: NDArray[Any], area_lo: float, area_hi: float, coarse: bool = False
    ) -> FloatArray | None:
        """The clockwise 4-gon of a blue contour of area in [area_lo, area_hi], or None.

        On a ``coarse`` pyramid level a small plate's outline is ragged, so the solidity
        asked there is 15 % lower; the full-resolution outline must meet ``solidity_min``.
        """
        solidity = self.config.solidity_min * (0.85 if coarse else 1.0)
        area = cv2.contourArea(contour)
        if not area_lo <= area <= area_hi:
            return None
        quad = _hull_to_quad(cv2.convexHull(contour))
        if quad is None:
            return None
        quad_area = _signed_area(quad)
        if quad_area == 0.0 or area / abs(quad_area) < solidity:
            return None
        return quad if quad_area > 0 else quad[::-1].copy()

    def _blue_mask(self, bgr: Image) -> Image:
        """Chroma test for the plate's blue (255 where blue), brightness-invariant."""
        # A crop is a strided view; splitting a contiguous copy is three times faster.
        b, g, r = cv2.split(np.ascontiguousarray(bgr))
        chroma = cv2.subtract(b, cv2.max(g, r))
        mask = cv2.compare(
            chroma, cv2.convertScaleAbs(b, alpha=self.config.blue_chroma_min), cv2.CMP_GT
        )
        mask = cv2.bitwise_and(mask, _above(chroma, self.config.blue_level_min))
        return np.asarray(mask)

    def _plate_dots(
        self,
        img: Image,
        box: tuple[int, int, int, int],
        centre: FloatArray,
        area_range: tuple[float, float],
        roi: bool,
    ) -> tuple[_Found | None, str]:
        """The plate in ``box`` at full resolution, its 4-gon and its four dots, or why not.

        The plate is the blue region there of area in ``area_range`` (px²) that holds
        ``centre``, or else the largest such region.
        """
        h, w = img.shape[:2]
        bx0, by0, bx1, by1 = box
        contours, _ = cv2.findContours(
            self._blue_mask(img[by0:by1, bx0:bx1]), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE
        )
        plausible = [k for k in contours if area_range[0] <= cv2.contourArea(k) <= area_range[1]]
        if not plausible:
            return None, "no marker-sized blue plate"
        hint = (float(centre[0] - bx0), float(centre[1] - by0))
        holding = [k for k in plausible if cv2.pointPolygonTest(k, hint, False) >= 0]
        outline = max(holding or plausible, key=cv2.contourArea)
        rx, ry, rw, rh = cv2.boundingRect(outline)
        if roi and (
            (rx == 0 and bx0 > 0)
            or (ry == 0 and by0 > 0)
            or (rx + rw >= bx1 - bx0 and bx1 < w)
            or (ry + rh >= by1 - by0 and by1 < h)
        ):
            return None, "the plate runs out of the ROI"
        return self._measure(img, outline, (bx0, by0), area_range)

    def _measure(
        self,
        img: Image,
        outline: NDArray[Any],
        origin: tuple[int, int],
        area_range: tuple[float, float],
    ) -> tuple[_Found | None, str]:
        """The 4-gon and the four dots of the plate with the full-resolution ``outline``
        (a contour, in px relative to ``origin``), or why not."""
        cfg = self.config
        h, w = img.shape[:2]
        bx0, by0 = origin
        rx, ry, rw, rh = cv2.boundingRect(outline)
        corners = self._as_quad(outline, area_range[0], area_range[1])
        if corners is None:
            return None, "the blue plate is not a convex 4-gon"
        # From here on, work on the plate's bounding box (plus a pixel) only.
        x0, y0 = max(bx0 + rx - 1, 0), max(by0 + ry - 1, 0)
        x1, y1 = min(bx0 + rx + rw + 1, w), min(by0 + ry + rh + 1, h)
        crop = img[y0:y1, x0:x1]
        local = outline + np.array([bx0 - x0, by0 - y0], dtype=outline.dtype)
        offset = np.array([bx0, by0], dtype=np.float64)
        quad = _Quad(
            corners=corners + offset,
            area=abs(_signed_area(corners)),
            contour=outline.reshape(-1, 2).astype(np.float64) + offset,
        )
        # The plate: the blue region with its holes (the dots, §3.7.5) filled, united with
        # its convex hull shrunk by a pixel (a dot so close to the edge that noise opens
        # its hole to the outside stays in; the hull's ragged rim of mixed pixels stays
        # out). Nothing outside the plate can be a dot.
        plate = np.zeros(crop.shape[:2], np.uint8)
        cv2.fillConvexPoly(plate, cv2.convexHull(local), 1)
        plate = np.asarray(cv2.erode(plate, _ERODE_KERNEL))
        cv2.drawContours(plate, [local], -1, 1, thickness=cv2.FILLED)
        sel = plate > 0
        score = crop[..., 2].astype(np.int16) - crop[..., 0].astype(np.int16)
        vals = score[sel]
        if vals.size < 16:
            return None, "blue plate too small for dots"
        # Otsu on the redness over the plate: the blue against the red dots.
        as_u8 = ((vals.astype(np.int32) + 255) >> 1).astype(np.uint8).reshape(-1, 1)
        t_u8, _ = cv2.threshold(as_u8, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        above = vals[as_u8.ravel() > t_u8]
        if above.size == 0:
            return None, "no red on the blue plate"
        mid = vals.size // 2
        bg = float(np.partition(vals, mid)[mid])  # the median: the plate's blue level
        # The dots' own red: high in Otsu's upper class, which also holds mixed edge pixels.
        top = (9 * (above.size - 1)) // 10
        peak = float(np.partition(above, top)[top])
        blue_level = float(crop[..., 0][sel].mean())
        if peak <= 0.0 or peak - bg < cfg.dot_contrast_min * max(blue_level, 1.0):
            return None, "no red dots of enough contrast on the blue plate"
        # Half-way between the blue and the red: a component is a dot's > 50 % coverage.
        # R − G keeps out what is merely less blue: the plate's rim, where blue mixes with
        # a dark or grey surround, scores above the half-way mark too, but is not red.
        thr = 0.5 * (bg + peak)
        rg = crop[..., 2].astype(np.int16) - crop[..., 1].astype(np.int16)
        rg_red = rg[sel][as_u8.ravel() > t_u8]
        rg_top = float(np.partition(rg_red, top)[top])
        binary = ((score > thr) & (rg > 0.3 * rg_top)).astype(np.uint8) & plate
        n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
        area_lo = max(cfg.dot_area_min_px, cfg.dot_area_fraction[0] * quad.area)
        area_hi = cfg.dot_area_fraction[1] * quad.area
        comp_area = stats[1:, cv2.CC_STAT_AREA]
        keep = np.flatnonzero((comp_area >= area_lo) & (comp_area <= area_hi)) + 1
        if len(keep) != 4:
            return None, f"{len(keep)} red dots on the blue plate, need 4"
        areas = stats[keep, cv2.CC_STAT_AREA].astype(np.float64)
        if areas.max() > cfg.dot_area_spread_max * areas.min():
            return None, "the red dots differ too much in size"
        # A dot cut by the image's edge has its centroid pulled inwards: not a measurement.
        g = cfg.dot_mask_grow_px
        left = stats[keep, cv2.CC_STAT_LEFT] + x0
        top = stats[keep, cv2.CC_STAT_TOP] + y0
        right = left + stats[keep, cv2.CC_STAT_WIDTH] - 1
        bottom = top + stats[keep, cv2.CC_STAT_HEIGHT] - 1
        if (
            left.min() - g <= 0
            or top.min() - g <= 0
            or right.max() + g >= w - 1
            or bottom.max() + g >= h - 1
        ):
            return None, "a red dot touches the image's edge"
        # Weight = redness above the blue level: linear in each pixel's red coverage. Each
        # dot's window is its component grown by dot_mask_grow_px (a grey dilation of the
        # label image; dots lie further apart than that). The growth stays off the plate's
        # rim: a rim pixel mixes blue with the background, which would weigh like red.
        lut = np.zeros(n, np.uint16)
        lut[keep] = np.arange(1, 5, dtype=np.uint16)
        own = lut[labels]
        grown = own
        if cfg.dot_mask_grow_px > 0:
            core = cv2.erode(plate, _ERODE_KERNEL)
            grown = np.maximum(own, cv2.dilate(own, self._grow_kernel) * core)
        grown = grown.ravel()
        weight = (score.astype(np.float64) - bg).ravel()
        xs, ys = _pixel_grid(score.shape)
        total = np.bincount(grown, weights=weight, minlength=5)[1:]
        if np.any(total <= 0.0):
            return None, "a red dot without weight above the blue"
        cx = np.bincount(grown, weights=weight * xs, minlength=5)[1:] / total
        cy = np.bincount(grown, weights=weight * ys, minlength=5)[1:] / total
        cents = np.empty((4, 2))
        cents[:, 0] = cx + x0
        cents[:, 1] = cy + y0
        return self._order(cents, areas, quad)

    def _order(
        self, cents: FloatArray, areas: FloatArray, quad: _Quad
    ) -> tuple[_Found | None, str]:
        cfg = self.config
        order = order_dots(
            cents,
            layout=cfg.marker_dots,
            previous=self._prev,
            order_gap=cfg.order_gap,
            shape_tolerance=cfg.shape_tolerance,
        )
        if order.points is None or order.index is None:
            return None, order.reason
        found = _Found(
            points=order.points,
            areas=areas[order.index],
            quad=quad,
            rms_px=order.rms_px,
            by_continuity=order.by_continuity,
        )
        return found, ""


@dataclass(frozen=True)
class DotOrder:
    """Result of :func:`order_dots`.

    Attributes:
        points: the 4×2 dots in the marker's order, or ``None`` when they cannot be ordered.
        index: ``points == dots[index]`` for the input ``dots``; ``None`` with ``points``.
        rms_px: RMS residual (px) of the affine fit of the layout to ``points`` (NaN when
            not ordered).
        by_continuity: the order came from the previous detection, not from the geometry.
        reason: why not, when ``points`` is ``None``; empty otherwise.
    """

    points: FloatArray | None
    index: NDArray[np.intp] | None
    rms_px: float
    by_continuity: bool
    reason: str


@functools.lru_cache(maxsize=16)
def _layout_residual(layout: tuple[tuple[float, float], ...]) -> FloatArray:
    # Residual projector of the least-squares affine fit from the layout: r = R·p.
    x = np.c_[np.asarray(layout, dtype=np.float64), np.ones(4)]
    r: FloatArray = np.eye(4) - x @ np.linalg.pinv(x)
    r.setflags(write=False)
    return r


def order_dots(
    dots: FloatArray,
    *,
    layout: tuple[tuple[float, float], ...] = MARKER_DOTS_MM,
    previous: FloatArray | None = None,
    order_gap: float = 0.03,
    shape_tolerance: float = 0.05,
) -> DotOrder:
    """Put four dot centres (4×2 px, any order) in the marker's order.

    The dots are sorted clockwise on screen; of the four cyclic rotations, the one whose
    affine fit from ``layout`` leaves the smallest residual wins. An affine map keeps the
    long parallel side long, so only one rotation fits, however the marker is turned.
    When the best two fits differ by less than ``order_gap`` times the marker's size (the
    square root of the dots' 4-gon area), the rotation nearest to ``previous`` (4×2 px, the
    last detection) is taken instead, if it lies within 0.35 sizes. Dots that do not form
    a convex 4-gon, or whose best fit exceeds ``shape_tolerance`` sizes, are not the marker.
    """
    pts = np.asarray(dots, dtype=np.float64)
    # Four points: plain floats are several times faster here than numpy calls.
    xy = pts.tolist()
    mx = 0.25 * (xy[0][0] + xy[1][0] + xy[2][0] + xy[3][0])
    my = 0.25 * (xy[0][1] + xy[1][1] + xy[2][1] + xy[3][1])
    # Ascending angle with y down: clockwise on screen.
    order = sorted(range(4), key=lambda i: math.atan2(xy[i][1] - my, xy[i][0] - mx))
    idx = np.array(order, dtype=np.intp)
    cyc = pts[idx]

    def fail(why: str) -> DotOrder:
        return DotOrder(None, None, float("nan"), False, why)

    c = [xy[i] for i in order]
    area2 = 0.0
    for i in range(4):
        (ax, ay), (bx, by), (qx, qy) = c[i], c[(i + 1) % 4], c[(i + 2) % 4]
        if (bx - ax) * (qy - by) - (by - ay) * (qx - bx) <= 0.0:
            return fail("the four dots do not form a convex 4-gon")
        area2 += ax * by - bx * ay
    size = math.sqrt(0.5 * abs(area2))
    rolled = cyc[_ROLLS]  # rolled[k] starts at the k-th dot of the cycle
    res = np.matmul(_layout_residual(tuple(layout)), rolled)
    rms = np.sqrt(np.sum(res * res, axis=(1, 2)) / 4.0).tolist()
    ranked = sorted(range(4), key=rms.__getitem__)
    k = ranked[0]
    if rms[k] > shape_tolerance * size:
        return fail("the four dots do not have the marker's shape")
    by_continuity = False
    if rms[ranked[1]] - rms[k] < order_gap * size:
        if previous is None:
            return fail("dot order ambiguous, and no previous detection to follow")
        dist = np.mean(
            np.linalg.norm(rolled - np.asarray(previous, dtype=np.float64), axis=2), axis=1
        )
        k = int(np.argmin(dist))
        if dist[k] > 0.35 * size:
            return fail("dot order ambiguous, and the marker moved too far to follow")
        if rms[k] > shape_tolerance * size:
            return fail("the four dots do not have the marker's shape")
        by_continuity = True
    return DotOrder(rolled[k], idx[_ROLLS[k]], rms[k], by_continuity, "")


# --- per-camera filter (§3.7.7) ----------------------------------------------------------


def alpha_lower_bound(controller_rate_hz: float, camera_rate_hz: float) -> float:
    """The thesis's lower bound for the averaging factor α (eq. 3.39), clipped to 1.

    ``1 ≥ α ≥ f_controller / f_camera``: the averager must settle within about one
    controller period, or the controller sees stale, lagging points. A controller as fast
    as the camera or faster (the default cell: 50 Hz against 30 Hz) leaves only α = 1.
    """
    _check(
        controller_rate_hz > 0, "filter.controller_rate_hz", controller_rate_hz, "must be positive"
    )
    _check(camera_rate_hz > 0, "filter.camera_rate_hz", camera_rate_hz, "must be positive")
    return min(1.0, controller_rate_hz / camera_rate_hz)


@dataclass(frozen=True)
class FilterConfig:
    """Settings of :class:`MarkerFilter`.

    Attributes:
        alpha: exponential-averaging factor in (0, 1]; 1 passes detections through. The
            thesis's bound (eq. 3.39) is ``α ≥ f_controller / f_camera``; see
            :func:`alpha_lower_bound` and :meth:`check_rates`.
        max_jump_px: a detection with any dot farther than this (px) from its predecessor is
            an outlier; the filter holds the last value and counts it.
        affine_tol_px: largest RMS residual (px) of the affine fit of the reference points to
            a detection; beyond it the frame is rejected. Ignored until a reference is set.
        reacquire_after: after this many consecutive rejected or missing frames the next
            detection restarts the filter instead of being compared with stale values.
    """

    alpha: float = 1.0
    max_jump_px: float = 25.0
    affine_tol_px: float = 2.0
    reacquire_after: int = 5

    def __post_init__(self) -> None:
        _check(0.0 < self.alpha <= 1.0, "filter.alpha", self.alpha, "must lie in (0, 1]")
        _check(self.max_jump_px > 0, "filter.max_jump_px", self.max_jump_px, "must be positive")
        _check(
            self.affine_tol_px > 0, "filter.affine_tol_px", self.affine_tol_px, "must be positive"
        )
        _check(
            self.reacquire_after >= 1,
            "filter.reacquire_after",
            self.reacquire_after,
            "must be at least 1",
        )

    def check_rates(self, controller_rate_hz: float, camera_rate_hz: float) -> None:
        """Raise ConfigError (key ``filter.alpha``) when α is below the eq. 3.39 bound."""
        bound = alpha_lower_bound(controller_rate_hz, camera_rate_hz)
        _check(
            self.alpha >= bound - 1e-12,
            "filter.alpha",
            self.alpha,
            f"must be at least f_controller / f_camera = {bound:.3g} (thesis eq. 3.39)",
        )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> FilterConfig:
        """Build from a plain mapping (a YAML section); unknown keys raise ConfigError."""
        cfg: FilterConfig = _from_mapping(cls, "filter", data)
        return cfg


FilterStatus = Literal["accepted", "restarted", "outlier", "inconsistent", "missing", "empty"]


@dataclass
class MarkerFilter:
    """Per-camera outlier rejection, affine-consistency check and exponential averaging.

    ``update`` takes each new tracker result (or ``None``) and returns the value to hand to
    the controller: the filtered detection, the held last value after a rejection, or
    ``None`` while nothing valid has been seen. ``status`` says which case the last call was.

    Attributes:
        config: the settings.
        reference: 4×2 reference points (px) of the affine-consistency check, or ``None``.
        rejected_jumps: frames rejected because a dot jumped more than ``max_jump_px``.
        rejected_affine: frames rejected by the affine-consistency check.
        missing: frames with no detection.
        status: what the last :meth:`update` did.
    """

    config: FilterConfig = field(default_factory=FilterConfig)
    reference: FloatArray | None = None
    rejected_jumps: int = 0
    rejected_affine: int = 0
    missing: int = 0
    status: FilterStatus = "empty"
    _state: FloatArray | None = field(default=None, init=False, repr=False)
    _last_raw: FloatArray | None = field(default=None, init=False, repr=False)
    _held: MarkerDetection | None = field(default=None, init=False, repr=False)
    _bad_run: int = field(default=0, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.reference is not None:
            self.set_reference(self.reference)

    @property
    def rejections(self) -> int:
        """All rejected frames (jumps plus affine inconsistencies)."""
        return self.rejected_jumps + self.rejected_affine

    def set_reference(self, points: object) -> None:
        """Set the reference points (4×2 px) of the affine-consistency check."""
        ref = np.asarray(points, dtype=np.float64)
        _check(
            ref.shape == (4, 2) and bool(np.all(np.isfinite(ref))),
            "filter.reference",
            points,
            "must be 4×2 finite pixel coordinates",
        )
        self.reference = ref

    def reset(self) -> None:
        """Forget the filter state (counters stay)."""
        self._state = None
        self._last_raw = None
        self._held = None
        self._bad_run = 0
        self.status = "empty"

    def update(self, detection: MarkerDetection | None) -> MarkerDetection | None:
        """Feed one tracker result; returns the filtered, or held, detection (or ``None``)."""
        cfg = self.config
        if detection is None:
            self.missing += 1
            self._bad_run += 1
            self.status = "missing"
            return self._held
        pts = np.asarray(detection.points, dtype=np.float64)
        rms = float("nan")
        if self.reference is not None:
            try:
                rms = lie.fit(self.reference, pts).rms_px
            except lie.AffineError:
                rms = float("inf")
            if not rms <= cfg.affine_tol_px:
                self.rejected_affine += 1
                self._bad_run += 1
                self.status = "inconsistent"
                return self._held
        restart = self._state is None or self._bad_run >= cfg.reacquire_after
        if not restart:
            assert self._last_raw is not None
            jump = float(np.max(np.linalg.norm(pts - self._last_raw, axis=1)))
            if jump > cfg.max_jump_px:
                self.rejected_jumps += 1
                self._bad_run += 1
                self.status = "outlier"
                return self._held
        if restart or self._state is None:
            state = pts.copy()
            self.status = "accepted" if self._state is None else "restarted"
        else:
            state = self._state + cfg.alpha * (pts - self._state)
            self.status = "accepted"
        self._state = state
        self._last_raw = pts
        self._bad_run = 0
        self._held = MarkerDetection(
            points=state.copy(),
            blob_areas=np.asarray(detection.blob_areas, dtype=np.float64),
            polygon_fit_px=detection.polygon_fit_px,
            affine_rms_px=rms if self.reference is not None else detection.affine_rms_px,
        )
        return self._held


# --- dice finder ---------------------------------------------------------------------------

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


@dataclass(frozen=True)
class DiceConfig:
    """Settings of :func:`find_dice`.

    Attributes:
        hues: (colour name, hue from, hue to) on OpenCV's 0..180 hue scale; a range may wrap
            through 0 (from > to), as red does.
        saturation_min: HSV saturation (0..255) a die's pixels must exceed.
        value_min: HSV value (0..255) a die's pixels must exceed.
        area_px: (min, max) silhouette area of one die, px².
        solidity_min: the silhouette must fill this fraction of its convex hull.
    """

    hues: tuple[tuple[str, float, float], ...] = DEFAULT_DICE_HUES
    saturation_min: int = 160
    value_min: int = 40
    area_px: tuple[float, float] = (40.0, 6000.0)
    solidity_min: float = 0.85

    def __post_init__(self) -> None:
        for entry in self.hues:
            _check(
                len(entry) == 3 and 0.0 <= entry[1] <= 180.0 and 0.0 <= entry[2] <= 180.0,
                "dice.hues",
                entry,
                "each entry is (name, hue from, hue to) in 0..180",
            )
        _check(
            0 <= self.saturation_min < 255,
            "dice.saturation_min",
            self.saturation_min,
            "must lie in [0, 255)",
        )
        _check(0 <= self.value_min < 255, "dice.value_min", self.value_min, "must lie in [0, 255)")
        a = self.area_px
        _check(
            len(a) == 2 and 0.0 < a[0] < a[1],
            "dice.area_px",
            a,
            "must be (min, max) with 0 < min < max",
        )
        _check(
            0.0 < self.solidity_min <= 1.0,
            "dice.solidity_min",
            self.solidity_min,
            "must lie in (0, 1]",
        )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> DiceConfig:
        """Build from a plain mapping (a YAML section); unknown keys raise ConfigError."""
        cfg: DiceConfig = _from_mapping(cls, "dice", data)
        return cfg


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
    colored = cv2.bitwise_and(_above(sat, cfg.saturation_min), _above(val, cfg.value_min))
    # Shading levels come from the unsmoothed value (max of B, G, R): a top face seen at a
    # low angle may be only a few pixels tall.
    raw_val = np.asarray(np.max(img, axis=2))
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
        for c in contours:
            area = cv2.contourArea(c)
            if not cfg.area_px[0] <= area <= cfg.area_px[1]:
                continue
            hull = cv2.convexHull(c)
            hull_area = cv2.contourArea(hull)
            if hull_area <= 0 or area / hull_area < cfg.solidity_min:
                continue
            if any(
                cv2.pointPolygonTest(c, (float(p[0]), float(p[1])), False) >= 0
                for pts in marker_pts
                for p in pts
            ):
                continue
            top = _top_face(c, raw_val)
            if top is None:
                continue
            top = _order_from_upper_left(top)
            centre = _diagonal_intersection(top)
            out.append(DiceDetection(color=name, center=centre, corners=top, area_px=float(area)))
    out.sort(key=lambda d: float(d.center[0]))
    return out


def _top_face(contour: NDArray[Any], val: NDArray[np.uint8]) -> FloatArray | None:
    """The top face's 4 corners (px) from a die's silhouette, or ``None``."""
    pts = contour.reshape(-1, 2).astype(np.float64)
    hull = cv2.convexHull(contour)
    peri = cv2.arcLength(hull, True)
    for eps in (0.02, 0.03, 0.045, 0.06, 0.08):
        approx = cv2.approxPolyDP(hull, eps * peri, True).reshape(-1, 2).astype(np.float64)
        if len(approx) <= 6:
            if len(approx) == 6:
                hexagon = _refine_polygon(pts, approx)
                if _is_cube_hexagon(hexagon):
                    return _top_from_hexagon(hexagon)
            break
    quad = _hull_to_quad(hull)
    if quad is None:
        return None
    top = _upper_face(contour, val)
    if top is None:
        return _refine_polygon(pts, quad)  # one uniformly lit face: the top face alone
    top_hull = cv2.convexHull(top)
    top_quad = _hull_to_quad(top_hull)
    if top_quad is None:
        return None
    return _refine_polygon(top.reshape(-1, 2).astype(np.float64), top_quad)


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
    if _signed_area(pts) < 0:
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


# --- geometry helpers ------------------------------------------------------------------


def _above(a: NDArray[Any], level: float) -> Image:
    """255 where the uint8 image ``a`` exceeds ``level``, else 0."""
    _, out = cv2.threshold(a, level, 255, cv2.THRESH_BINARY)
    return np.asarray(out, dtype=np.uint8)


def _hull_to_quad(hull: NDArray[Any]) -> FloatArray | None:
    """Four dominant corners of a convex hull (§3.7.4), or ``None`` for fewer than four.

    Douglas–Peucker with growing tolerance first; when it jumps past four vertices (the
    corners of a small blob are rounded), the vertex cutting the smallest triangle off is
    dropped until four remain (Visvalingam–Whyatt).
    """
    peri = cv2.arcLength(hull, True)
    more: FloatArray | None = None
    for eps in _APPROX_EPS:
        approx = cv2.approxPolyDP(hull, eps * peri, True).reshape(-1, 2).astype(np.float64)
        if len(approx) == 4:
            return approx
        if len(approx) < 4:
            break
        more = approx
    if more is None:
        return None
    poly = more
    while len(poly) > 4:
        prev = np.roll(poly, 1, axis=0)
        nxt = np.roll(poly, -1, axis=0)
        tri = np.abs(
            (poly - prev)[:, 0] * (nxt - prev)[:, 1] - (poly - prev)[:, 1] * (nxt - prev)[:, 0]
        )
        poly = np.delete(poly, int(np.argmin(tri)), axis=0)
    return poly


_GRIDS: dict[tuple[int, int], tuple[FloatArray, FloatArray]] = {}


def _pixel_grid(shape: tuple[int, ...]) -> tuple[FloatArray, FloatArray]:
    """Flattened x and y pixel coordinates of an array of ``shape`` (cached, read-only)."""
    key = (int(shape[0]), int(shape[1]))
    grid = _GRIDS.get(key)
    if grid is None:
        if len(_GRIDS) > 256:
            _GRIDS.clear()
        hh, ww = key
        xs = np.tile(np.arange(ww, dtype=np.float64), hh)
        ys = np.repeat(np.arange(hh, dtype=np.float64), ww)
        xs.setflags(write=False)
        ys.setflags(write=False)
        grid = _GRIDS[key] = (xs, ys)
    return grid


def _signed_area(p: FloatArray) -> float:
    """Shoelace area; positive when the points run clockwise on screen (y down)."""
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(x[:-1] @ y[1:] - x[1:] @ y[:-1] + x[-1] * y[0] - x[0] * y[-1])


def _rms_distance_to_polygon(pts: FloatArray, poly: FloatArray) -> float:
    """RMS distance (px) of ``pts`` from the boundary of the convex, clockwise ``poly``.

    Uses signed distances to the edge lines: exact inside the polygon and next to an edge,
    at most √2 short in the corner regions outside it.
    """
    if pts.size == 0:
        return 0.0
    edge = poly[_ROLLS[1]] - poly
    normal = np.stack([edge[:, 1], -edge[:, 0]], axis=1) / np.hypot(edge[:, 0], edge[:, 1])[:, None]
    # Outward normals of a clockwise (y-down) polygon: (ey, −ex) points to the left of the
    # edge on screen, which is outside for a clockwise traversal.
    signed = pts @ normal.T - np.sum(normal * poly, axis=1)
    d = np.max(signed, axis=1)
    return math.sqrt(float(d @ d) / len(d))
