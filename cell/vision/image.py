"""Image checks and polygon helpers shared by the marker tracker and the dice finder.

:func:`check_image` is the strict input check: it raises :class:`ImageError` (a
``ValueError``) with a sentence that says what is wrong. The trackers call it and turn the
error into "not found", so bad input never raises from them.

The helpers work in pixel coordinates as OpenCV has them: x right, y down, integer values at
pixel centres.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from cell.core.types import FloatArray, Image

__all__ = ["MIN_IMAGE_SIDE", "ImageError", "above", "check_image", "hull_to_quad", "signed_area"]

# The smallest image side (px) worth searching.
MIN_IMAGE_SIDE = 8
# Epsilons (fractions of the hull perimeter) tried in turn to reduce a hull to 4 vertices.
_APPROX_EPS = (0.02, 0.04, 0.06, 0.08, 0.11)


class ImageError(ValueError):
    """An input that is not an H×W×3 BGR uint8 image; the message says what is wrong."""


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
    if min(image.shape[:2]) < MIN_IMAGE_SIDE:
        raise ImageError(f"image too small: {image.shape[1]}×{image.shape[0]} px")
    out: Image = np.ascontiguousarray(image)
    return out


def above(a: NDArray[Any], level: float) -> Image:
    """255 where the uint8 image ``a`` exceeds ``level`` (grey levels), else 0."""
    _, out = cv2.threshold(a, level, 255, cv2.THRESH_BINARY)
    return np.asarray(out, dtype=np.uint8)


def hull_to_quad(hull: NDArray[Any]) -> FloatArray | None:
    """Four dominant corners (4×2 px) of a convex hull (§3.7.4), or ``None`` for fewer.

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


def signed_area(p: FloatArray) -> float:
    """Shoelace area of the polygon ``p`` (N×2 px), px²; positive when it runs clockwise on
    screen (y down)."""
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(x[:-1] @ y[1:] - x[1:] @ y[:-1] + x[-1] * y[0] - x[0] * y[-1])
