"""Synthetic camera images of the marker and of dice, with exact ground truth.

The tracker's unit tests draw their own images here rather than depending on the simulated
cell: a blue trapezoid with four red dots, seen through a pinhole camera (rotation in the
image, tilt away from the camera, sub-pixel position), anti-aliased by 8× supersampling so
that every pixel holds its true area coverage. Ground truth is the projection of each dot's
centre, in OpenCV's pixel convention (integer coordinates are pixel centres).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
Image = NDArray[np.uint8]

# The marker as drawn here, in mm on the marker plane, x right and y down when upright:
# the simulated cell's (120/80 × 75 mm trapezoid, 14 mm dots inset 12 mm from the edges).
TRAPEZOID_MM = np.array([[-60.0, -37.5], [60.0, -37.5], [40.0, 37.5], [-40.0, 37.5]])
DOTS_MM = np.array([[-44.38066, -25.5], [44.38066, -25.5], [30.78066, 25.5], [-30.78066, 25.5]])
DOT_RADIUS_MM = 7.0

BLUE = (200.0, 70.0, 35.0)  # BGR
RED = (40.0, 35.0, 215.0)
TABLE = (120.0, 125.0, 128.0)

SUPERSAMPLE = 8
_SHIFT = 8  # fixed-point bits for cv2 drawing


@dataclass(frozen=True)
class View:
    """Where the marker sits in the image.

    Attributes:
        center: image position of the marker origin, px.
        width_px: apparent width of the trapezoid's top edge, px, at zero tilt.
        rotation_deg: rotation in the image plane, clockwise on screen.
        tilt_deg: rotation of the marker plane away from the camera.
        tilt_axis_deg: direction in the marker plane of the tilt axis (0: about x).
    """

    center: tuple[float, float] = (320.0, 240.0)
    width_px: float = 56.0
    rotation_deg: float = 0.0
    tilt_deg: float = 0.0
    tilt_axis_deg: float = 0.0


def _project(view: View, pts_mm: FloatArray) -> FloatArray:
    """Pinhole projection of marker-plane points (mm) to image pixels."""
    distance_mm = 2500.0
    focal = view.width_px * distance_mm / 120.0
    a = math.radians(view.tilt_axis_deg)
    axis = np.array([math.cos(a), math.sin(a), 0.0])
    rot_tilt, _ = cv2.Rodrigues(axis * math.radians(view.tilt_deg))
    p3 = np.c_[pts_mm, np.zeros(len(pts_mm))] @ rot_tilt.T
    p3[:, 2] += distance_mm
    uv = focal * p3[:, :2] / p3[:, 2:3]
    r = math.radians(view.rotation_deg)
    rot = np.array([[math.cos(r), -math.sin(r)], [math.sin(r), math.cos(r)]])
    out: FloatArray = uv @ rot.T + np.asarray(view.center)
    return out


def _circle_mm(center: FloatArray, radius: float, n: int = 96) -> FloatArray:
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    return np.c_[center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)]


def _fill(canvas: FloatArray, poly_px: FloatArray, color: tuple[float, ...]) -> None:
    pts = np.round(poly_px * (1 << _SHIFT)).astype(np.int32)
    cv2.fillPoly(canvas, [pts], color, lineType=cv2.LINE_8, shift=_SHIFT)


def _composite(
    image: FloatArray, shapes: list[tuple[FloatArray, tuple[float, ...]]], pad: int = 3
) -> None:
    """Draw filled polygons (image px) onto ``image`` with exact area anti-aliasing."""
    allpts = np.vstack([p for p, _ in shapes])
    h, w = image.shape[:2]
    x0 = max(math.floor(allpts[:, 0].min()) - pad, 0)
    y0 = max(math.floor(allpts[:, 1].min()) - pad, 0)
    x1 = min(math.ceil(allpts[:, 0].max()) + pad, w)
    y1 = min(math.ceil(allpts[:, 1].max()) + pad, h)
    if x1 <= x0 or y1 <= y0:
        return
    s = SUPERSAMPLE
    hi = np.zeros(((y1 - y0) * s, (x1 - x0) * s, 3), np.float32)
    cover = np.zeros(((y1 - y0) * s, (x1 - x0) * s), np.float32)
    for poly, color in shapes:
        # Low-res coordinate x maps to high-res (x + 0.5)·s − 0.5 (pixel centres).
        hp = (poly - [x0, y0] + 0.5) * s - 0.5
        _fill(hi, hp, color)
        _fill(cover, hp, (1.0,))
    size = (x1 - x0, y1 - y0)
    lo = cv2.resize(hi, size, interpolation=cv2.INTER_AREA)
    alpha = cv2.resize(cover, size, interpolation=cv2.INTER_AREA)[..., None]
    region = image[y0:y1, x0:x1]
    region[:] = region * (1.0 - alpha) + lo


def background(
    shape: tuple[int, int] = (480, 640), seed: int = 0, texture: float = 12.0
) -> FloatArray:
    """A grey table with a smooth shading gradient and some low-contrast texture (float)."""
    return _background(shape, seed % 16, texture).copy()


@functools.lru_cache(maxsize=32)
def _background(shape: tuple[int, int], seed: int, texture: float) -> FloatArray:
    rng = np.random.default_rng(seed)
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    grad = 1.0 + 0.15 * (xx / w - 0.5) - 0.1 * (yy / h - 0.5)
    img = np.empty((h, w, 3), np.float32)
    img[:] = np.asarray(TABLE, np.float32)
    img *= grad[..., None]
    blobs = cv2.resize(rng.normal(0.0, texture, (h // 16 + 1, w // 16 + 1, 3)), (w, h))
    img += blobs.astype(np.float32)
    return img


def draw_marker(
    image: FloatArray, view: View, dots: int = 4, layout_mm: FloatArray = DOTS_MM
) -> FloatArray:
    """Draw the marker (trapezoid plus ``dots`` of its four dots, centred at ``layout_mm``
    on the plate); returns the true dot centres in px (4×2)."""
    shapes = [(_project(view, TRAPEZOID_MM), BLUE)]
    for i in range(dots):
        shapes.append((_project(view, _circle_mm(layout_mm[i], DOT_RADIUS_MM)), RED))
    _composite(image, shapes)
    return _project(view, layout_mm)


def draw_quad(image: FloatArray, corners: FloatArray, color: tuple[float, ...]) -> None:
    """A filled anti-aliased polygon (image px)."""
    _composite(image, [(np.asarray(corners, np.float64), color)])


def draw_disc(
    image: FloatArray, center: tuple[float, float], r: float, color: tuple[float, ...]
) -> None:
    """A filled anti-aliased disc (image px)."""
    _composite(image, [(_circle_mm(np.asarray(center), r), color)])


def finish(image: FloatArray, brightness: float = 1.0, noise: float = 0.0, seed: int = 0) -> Image:
    """Scale brightness, add Gaussian noise (σ in grey levels) and quantise to BGR uint8."""
    out = image * brightness
    if noise > 0:
        out = out + np.random.default_rng(seed).normal(0.0, noise, out.shape)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def marker_image(
    view: View | None = None,
    *,
    shape: tuple[int, int] = (480, 640),
    brightness: float = 1.0,
    noise: float = 0.0,
    seed: int = 0,
    layout_mm: FloatArray = DOTS_MM,
) -> tuple[Image, FloatArray]:
    """One image with the marker (its dots at ``layout_mm`` on the plate); returns (BGR uint8
    image, 4×2 true dot centres in px)."""
    img = background(shape, seed)
    truth = draw_marker(img, view or View(), layout_mm=layout_mm)
    return finish(img, brightness, noise, seed), truth


# --- dice -------------------------------------------------------------------------------

DICE_COLORS: dict[str, tuple[float, float, float]] = {
    "red": (40.0, 40.0, 210.0),
    "green": (60.0, 180.0, 50.0),
    "blue": (200.0, 80.0, 30.0),
    "yellow": (40.0, 210.0, 220.0),
}


def draw_die(
    image: FloatArray,
    color: tuple[float, float, float],
    center: tuple[float, float],
    size_px: float = 20.0,
    yaw_deg: float = 30.0,
    elevation_deg: float = 25.0,
) -> FloatArray:
    """A cube seen from above at ``elevation_deg``, parallel projection, shaded per face.

    Returns the 4×2 image corners of its top face.
    """
    e = math.radians(elevation_deg)
    y = math.radians(yaw_deg)
    half = size_px / 2.0
    # Cube corners in a world frame (x right, y away from the camera, z up), then a camera
    # looking along +y, tilted down by e: image u = x, image v = -(y sin e + z cos e).
    cube = np.array([[sx, sy, sz] for sz in (1, -1) for sy in (-1, 1) for sx in (-1, 1)]) * half
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    pw = cube @ rz.T

    def proj(p: FloatArray) -> FloatArray:
        u = p[:, 0]
        v = -(p[:, 1] * math.sin(e) + p[:, 2] * math.cos(e))
        return np.c_[u, v] + np.asarray(center)

    img_pts = proj(pw)
    top = img_pts[[0, 1, 3, 2]]
    light = np.array([0.3, -0.5, 0.8])
    light /= np.linalg.norm(light)
    faces = []
    # Side faces facing the camera (normal with a negative y component in world).
    for idx, normal in (
        ([4, 5, 1, 0], np.array([0, -1.0, 0])),
        ([5, 7, 3, 1], np.array([1.0, 0, 0])),
        ([7, 6, 2, 3], np.array([0, 1.0, 0])),
        ([6, 4, 0, 2], np.array([-1.0, 0, 0])),
    ):
        n = rz @ normal
        if n[1] < 0:  # faces the camera
            shade = 0.35 + 0.65 * max(0.0, float(n @ light))
            faces.append((img_pts[idx], tuple(c * shade for c in color)))
    shade_top = 0.35 + 0.65 * max(0.0, float(light[2]))
    faces.append((top, tuple(c * shade_top for c in color)))
    _composite(image, faces)
    return top
