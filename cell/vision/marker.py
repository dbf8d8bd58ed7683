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
   best fits the marker's dot layout (``dots``) under an affine map is taken. An affine map
   keeps parallel sides parallel and keeps their length ratio, so only the rotation that
   puts the long parallel side on top fits; the order is the marker's, not the image's,
   and does not swap while the tool turns. When the fit does not decide (extreme tilt),
   continuity with the previous detection does; when neither does, no detection. Four
   dots that fit no rotation well (``shape_tolerance``) are not the marker.

The contract order (shared with the simulator): seen from the front of the marker with the
long parallel side of the trapezoid on top, index 0 is upper-left, 1 upper-right,
2 lower-right, 3 lower-left. Pixel coordinates follow OpenCV: x right, y down, integer values
at pixel centres.

Bad input never raises from :meth:`MarkerTracker.detect`: ``None``, an empty array, a wrong
dtype or channel count, or NaNs give ``None``, and ``MarkerTracker.last_failure`` says why
(:func:`cell.vision.image.check_image` is the strict form).

:class:`TrackerConfig` is the config file's ``tracker.marker`` section; a setting out of
range raises :class:`~cell.core.errors.ConfigError` naming the key.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import Field, field_validator

from cell.core.types import FloatArray, Image, MarkerDetection
from cell.vision.image import (
    MIN_IMAGE_SIDE,
    ImageError,
    above,
    check_image,
    hull_to_quad,
    signed_area,
)
from cell.vision.settings import Settings

__all__ = [
    "MARKER_DOTS_MM",
    "DotLayout",
    "DotOrder",
    "MarkerTracker",
    "TrackerConfig",
    "TrackerStats",
    "check_layout",
    "order_dots",
]

DotLayout = tuple[tuple[float, float], ...]
"""The marker's four dot centres on its plate, (x, y) with x right and y down when upright,
in the contract order; any unit (only the shape matters: the fit is affine)."""

# Nominal centres of the four dots on the marker plate, mm, x right and y down with the long
# side on top, in the contract order: the simulated cell's marker (a 120/80 × 75 mm
# trapezoid, 14 mm dots ringed by 5 mm of blue). Only the shape matters (the fit is affine).
MARKER_DOTS_MM: DotLayout = (
    (-44.38, -25.5),
    (44.38, -25.5),
    (30.78, 25.5),
    (-30.78, 25.5),
)

_ERODE_KERNEL = np.ones((3, 3), np.uint8)
# _ROLLS[k] lists a cyclic order of four starting at its k-th element.
_ROLLS = (np.arange(4)[None, :] + np.arange(4)[:, None]) % 4


def check_layout(dots: DotLayout) -> DotLayout:
    """``dots`` if it is a usable marker layout, else ``ValueError`` saying why.

    Usable: four finite (x, y) pairs, running clockwise (x right, y down) from the
    upper-left dot, with the upper pair wider apart than the lower pair (by 5 % at least,
    so that the affine fit tells the four rotations apart).
    """
    pts = np.asarray(dots, dtype=np.float64)
    if pts.shape != (4, 2) or not bool(np.all(np.isfinite(pts))):
        raise ValueError("must be four finite (x, y) pairs")
    if signed_area(pts) <= 0.0:
        raise ValueError("must run clockwise (x right, y down) from the upper-left dot")
    top = float(np.linalg.norm(pts[1] - pts[0]))
    bottom = float(np.linalg.norm(pts[2] - pts[3]))
    if not top > 1.05 * bottom:
        raise ValueError("the upper pair of dots must lie wider apart than the lower pair")
    return tuple((float(x), float(y)) for x, y in pts)


class TrackerConfig(Settings):
    """Settings of :class:`MarkerTracker` (config key ``tracker.marker``), the marker's dot
    layout included. The defaults suit 320×240 to 1280×960 frames.

    Attributes:
        dots: the marker's dot layout (4×2, contract order, x right and y down when
            upright; any unit, mm by convention): the simulated cell's marker by default.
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
        shape_tolerance: largest RMS residual of the affine fit of ``dots`` to the detected
            dots, as a fraction of the marker's size (square root of the dots' 4-gon area).
        order_gap: the best and second-best cyclic orders must differ in residual by this
            fraction of the size for the geometry alone to decide the order.
        roi_tracking: search around the previous detection first.
        roi_margin: ROI margin around the previous trapezoid, as a fraction of its size...
        roi_margin_px: ... plus this many px.
    """

    section = "tracker.marker"

    dots: DotLayout = Field(
        MARKER_DOTS_MM,
        min_length=4,
        max_length=4,
        description="the marker's dot layout: 4 (x, y) dot centres, mm, x right, y down, "
        "clockwise from the upper-left with the wider pair on top (only the shape matters)",
    )
    blue_chroma_min: float = Field(
        0.25, gt=0.0, lt=1.0, description="blue when B − max(G, R) exceeds this fraction of B"
    )
    blue_level_min: int = Field(20, ge=0, lt=255, description="... and this many grey levels")
    segment_max_width: int = Field(
        320, ge=64, description="full-frame candidates on the first pyramid level this narrow"
    )
    pyramid: Literal["mean", "gaussian"] = Field(
        "mean", description="mean (2×2 averages) or gaussian (cv2.pyrDown, §3.7.1)"
    )
    marker_area_min_px: float = Field(100.0, gt=0.0, description="smallest trapezoid, px²")
    marker_area_max_fraction: float = Field(
        0.5, gt=0.0, le=1.0, description="largest trapezoid, fraction of the image"
    )
    solidity_min: float = Field(
        0.8, gt=0.0, le=1.0, description="the blue outline fills this much of its 4-gon"
    )
    dot_area_min_px: float = Field(1.0, ge=1.0, description="smallest dot, px²")
    dot_area_fraction: tuple[float, float] = Field(
        (0.002, 0.08), description="(min, max) dot area relative to the trapezoid's"
    )
    dot_area_spread_max: float = Field(4.0, ge=1.0, description="largest over smallest dot area")
    dot_contrast_min: float = Field(
        0.3, gt=0.0, description="dots' redness above the blue, fraction of the blue level"
    )
    dot_mask_grow_px: int = Field(
        1, ge=0, le=4, description="centroid window: a dot's component grown by this, px"
    )
    shape_tolerance: float = Field(
        0.05, gt=0.0, lt=0.5, description="largest RMS residual of the layout's fit, sizes"
    )
    order_gap: float = Field(
        0.03, gt=0.0, lt=0.5, description="margin (sizes) for the geometry to decide the order"
    )
    roi_tracking: bool = Field(True, description="search around the previous detection first")
    roi_margin: float = Field(0.4, ge=0.0, description="ROI margin, fraction of marker size")
    roi_margin_px: int = Field(12, ge=0, description="... plus this many px")

    @field_validator("dots")
    @classmethod
    def _dots(cls, v: DotLayout) -> DotLayout:
        return check_layout(v)

    @field_validator("dot_area_fraction")
    @classmethod
    def _dot_area_fraction(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not 0.0 < v[0] < v[1] < 1.0:
            raise ValueError("must be (min, max) with 0 < min < max < 1")
        return v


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
            affine fit of :attr:`TrackerConfig.dots` to the points).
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
        if x1 - x0 < MIN_IMAGE_SIDE or y1 - y0 < MIN_IMAGE_SIDE:
            return None, "ROI outside the image"
        area = abs(signed_area(self._prev_quad))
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
                        area=abs(signed_area(quad)) * scale * scale,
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
        quad = hull_to_quad(cv2.convexHull(contour))
        if quad is None:
            return None
        quad_area = signed_area(quad)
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
        mask = cv2.bitwise_and(mask, above(chroma, self.config.blue_level_min))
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
            area=abs(signed_area(corners)),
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
            layout=cfg.dots,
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
def _layout_residual(layout: DotLayout) -> FloatArray:
    # Residual projector of the least-squares affine fit from the layout: r = R·p.
    x = np.c_[np.asarray(layout, dtype=np.float64), np.ones(4)]
    r: FloatArray = np.eye(4) - x @ np.linalg.pinv(x)
    r.setflags(write=False)
    return r


def order_dots(
    dots: FloatArray,
    *,
    layout: DotLayout = MARKER_DOTS_MM,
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
