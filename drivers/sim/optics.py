"""Pinhole cameras of the simulated cell: poses, intrinsics, the matrices pybullet needs.

Camera frame (OpenCV's): x to the image's right, y down, z forward along the optical
axis. Pixel coordinates are OpenCV's too: the centre of pixel (column i, row j) is at
(i, j), so a centroid computed over pixel indices (``cv2.moments``) is directly
comparable with :meth:`PinholeCamera.project`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cell.core.types import FloatArray

# How far (px) the TinyRenderer's pixel grid sits from OpenCV's, per axis: with the
# textbook OpenGL matrix its images come out 0.5 px right and 0.5 px up. Measured by
# rendering discs at known places; tests/drivers/test_sim.py checks it end to end.
_RENDER_SHIFT_X = 0.0
_RENDER_SHIFT_Y = 1.0


def look_at_pose(position: FloatArray, target: FloatArray) -> FloatArray:
    """Camera-to-world pose (4×4) of a camera at ``position`` aimed at ``target`` (m).

    The image's "up" is the world's +z projected into the image plane; a camera looking
    straight up or down takes the world's +x as its image "up" instead.
    """
    pos = np.asarray(position, dtype=float)
    z = np.asarray(target, dtype=float) - pos
    n = np.linalg.norm(z)
    if n < 1e-9:
        raise ValueError("camera position and look_at coincide")
    z /= n
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.999 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, pos
    return pose


def orbit_position(
    target: FloatArray, distance: float, azimuth_deg: float, elevation_deg: float
) -> FloatArray:
    """Camera position at ``distance`` (m) from ``target``, azimuth measured from +x
    towards +y and elevation up from the horizontal (deg)."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    offset = distance * np.array(
        [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
    )
    return np.asarray(target, dtype=float) + offset


@dataclass(frozen=True)
class PinholeCamera:
    """An ideal pinhole camera.

    Attributes:
        width, height: image size in pixels.
        focal_px: focal length in pixels (square pixels).
        cx, cy: principal point in pixels (OpenCV convention).
        pose: camera-to-world transform, 4×4 (camera frame as in the module docstring).
        near, far: clipping distances for the renderer, m.
    """

    width: int
    height: int
    focal_px: float
    cx: float
    cy: float
    pose: FloatArray
    near: float = 0.05
    far: float = 30.0

    @staticmethod
    def focal_from_fov(fov_deg: float, height: int) -> float:
        """Focal length in pixels giving a vertical field of view of ``fov_deg``."""
        return (height / 2.0) / math.tan(math.radians(fov_deg) / 2.0)

    @property
    def intrinsic_matrix(self) -> FloatArray:
        """The 3×3 intrinsic matrix."""
        return np.array([[self.focal_px, 0.0, self.cx], [0.0, self.focal_px, self.cy], [0, 0, 1]])

    @property
    def world_to_camera(self) -> FloatArray:
        """World-to-camera transform, 4×4."""
        r, t = self.pose[:3, :3], self.pose[:3, 3]
        out = np.eye(4)
        out[:3, :3] = r.T
        out[:3, 3] = -r.T @ t
        return out

    def to_camera(self, points_world: FloatArray) -> FloatArray:
        """N×3 world points (m) in camera coordinates (m)."""
        w2c = self.world_to_camera
        return np.asarray(points_world, dtype=float) @ w2c[:3, :3].T + w2c[:3, 3]

    def project(self, points_world: FloatArray) -> FloatArray:
        """N×2 pixel coordinates of N×3 world points; NaN for points behind the camera."""
        pc = self.to_camera(np.atleast_2d(points_world))
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.column_stack(
                [self.cx + self.focal_px * pc[:, 0] / z, self.cy + self.focal_px * pc[:, 1] / z]
            )
        uv[z <= 1e-9] = np.nan
        return uv

    def view_matrix(self) -> list[float]:
        """pybullet's view matrix: OpenGL world-to-eye, 16 floats, column-major."""
        gl_from_cv = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL's eye looks down −z, y up
        view = gl_from_cv @ self.world_to_camera
        return [float(v) for v in view.flatten(order="F")]

    def projection_matrix(self, dx: float = 0.0, dy: float = 0.0) -> list[float]:
        """pybullet's projection matrix (OpenGL, column-major) for these intrinsics.

        ``dx``, ``dy`` shift the principal point by that many pixels (image jitter).
        """
        w, h, f, n, far = self.width, self.height, self.focal_px, self.near, self.far
        cx, cy = self.cx + dx + _RENDER_SHIFT_X, self.cy + dy + _RENDER_SHIFT_Y
        proj = np.array(
            [
                [2.0 * f / w, 0.0, 1.0 - 2.0 * cx / w, 0.0],
                [0.0, 2.0 * f / h, 2.0 * cy / h - 1.0, 0.0],
                [0.0, 0.0, -(far + n) / (far - n), -2.0 * far * n / (far - n)],
                [0.0, 0.0, -1.0, 0.0],
            ]
        )
        return [float(v) for v in proj.flatten(order="F")]

    def contains(self, uv: FloatArray, margin: float = 0.0) -> bool:
        """True when every pixel coordinate lies inside the image, ``margin`` px in."""
        uv = np.atleast_2d(uv)
        return bool(
            np.all(np.isfinite(uv))
            and np.all(uv[:, 0] >= margin)
            and np.all(uv[:, 0] <= self.width - 1 - margin)
            and np.all(uv[:, 1] >= margin)
            and np.all(uv[:, 1] <= self.height - 1 - margin)
        )
