"""A bumped camera: its background reference kept at calibration, checked at start and
before each job, and what its move invalidates.

A camera that was knocked makes the servo reach the image goal at the wrong place, with a
residual near zero. Calibration keeps each camera's background
(:func:`cell.vision.camera_shift.reference_image`, stored as a gray PNG); the runtime asks
:meth:`CameraGuard.check` with the cameras' newest frames when it starts and before every
job but a calibration. A camera whose image slid more than ``calibration.camera_moved_px``
(:func:`cell.vision.camera_shift.measure_shift`) is recorded moved (the store's
``camera_moved`` table, so a restart keeps it) and raises ``CAMERA_MOVED``. From then on:

- the calibration in force when it was found is invalid (:meth:`require_calibration`)
  until a new calibration is made, which stores new references;
- every target taught with that camera before it was found is invalid
  (:meth:`require_target`) until it is taught again.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from cell.core.errors import CameraMoved
from cell.core.types import Image
from cell.runtime.store import Store, TargetRecord
from cell.vision.camera_shift import (
    BackgroundReference,
    CameraShift,
    measure_shift,
    reference_image,
)

__all__ = ["CameraGuard", "recalibrates"]


def recalibrates(kind: str, request: Mapping[str, Any]) -> bool:
    """Whether a job of ``kind`` with ``request`` begins by calibrating (a ``calibrate``
    job, or a ``steps`` job whose first step is one): the check before it is skipped, as
    calibrating is what puts a moved camera right."""
    if kind == "calibrate":
        return True
    steps = request.get("steps") if kind == "steps" else None
    if not isinstance(steps, list) or not steps or not isinstance(steps[0], Mapping):
        return False
    return bool(steps[0].get("step") == "calibrate")


class CameraGuard:
    """The cameras' background references and the moves found against them.

    Args:
        store: where references and moves persist.
        bound_px: a shift beyond this (px) is a move; None turns the image check off
            (moves already recorded still invalidate what they invalidated).
    """

    def __init__(self, store: Store, bound_px: float | None) -> None:
        self.store = store
        self.bound_px = bound_px
        # camera -> (calibration id, reference image), decoded once per reference
        self._refs: dict[str, tuple[str, BackgroundReference]] = {}
        # camera -> (calibration id, dx, dy, detected at): the store's, read once, then kept
        # here as each move is recorded (the store writes on its own thread, off the loop)
        self._moves: dict[str, tuple[str, float | None, float | None, float]] | None = None
        # camera -> (calibration id, width, height) of references made by this process
        self._fresh: dict[str, tuple[str, int, int]] = {}

    def moves(self) -> dict[str, tuple[str, float | None, float | None, float]]:
        """Every camera recorded moved: camera -> (calibration id, dx, dy, Unix time)."""
        if self._moves is None:
            self._moves = dict(self.store.camera_moves())
        return self._moves

    def remember(self, calibration_id: str, images: Mapping[str, Image]) -> list[str]:
        """Store each camera's background reference for a new calibration (the robot at
        its calibration pose); returns the cameras stored."""
        out = []
        for camera, image in images.items():
            ref = reference_image(image)
            ok, png = cv2.imencode(".png", ref)
            if not ok:
                continue
            h, w = image.shape[:2]
            self.store.submit(
                self.store.save_camera_reference, calibration_id, camera, w, h, png.tobytes()
            )
            self._refs[camera] = (calibration_id, BackgroundReference.of(ref))
            self._fresh[camera] = (calibration_id, w, h)  # newer than the store may hold yet
            out.append(camera)
        return out

    def _reference(
        self, camera: str, width: int, height: int
    ) -> tuple[str, BackgroundReference] | None:
        fresh = self._fresh.get(camera)
        if fresh is not None:
            if (fresh[1], fresh[2]) != (width, height):
                return None
            return self._refs[camera]
        stored = self.store.camera_reference(camera)
        if stored is None or (stored[1], stored[2]) != (width, height):
            return None  # never calibrated with it, or not at this resolution
        cal_id = stored[0]
        cached = self._refs.get(camera)
        if cached is not None and cached[0] == cal_id:
            return cached
        decoded = cv2.imdecode(np.frombuffer(stored[3], np.uint8), cv2.IMREAD_GRAYSCALE)
        if decoded is None:
            return None
        ref = np.asarray(decoded, dtype=np.uint8)
        found = (cal_id, BackgroundReference.of(ref))
        self._refs[camera] = found
        return found

    def compare(self, images: Mapping[str, Image]) -> dict[str, tuple[str, CameraShift]]:
        """Each camera's shift against its newest reference: camera -> (that reference's
        calibration id, shift). Cameras without a reference are left out."""
        out = {}
        for camera, image in images.items():
            h, w = image.shape[:2]
            found = self._reference(camera, w, h)
            if found is not None:
                out[camera] = (found[0], measure_shift(found[1], image))
        return out

    def check(self, images: Mapping[str, Image]) -> list[CameraMoved]:
        """Compare the cameras' newest ``images`` with their references and record each
        camera found moved; returns one error per camera newly found moved (one already
        recorded against the same reference is not reported twice)."""
        if self.bound_px is None:
            return []
        known = self.moves()
        out = []
        for camera, (cal_id, shift) in self.compare(images).items():
            if not shift.moved(self.bound_px):
                continue
            prior = known.get(camera)
            if prior is not None and prior[0] == cal_id:
                continue
            dx = shift.dx_px if shift.found else None
            dy = shift.dy_px if shift.found else None
            self.moves()[camera] = (cal_id, dx, dy, time.time())
            self.store.submit(self.store.mark_camera_moved, camera, cal_id, dx, dy)
            out.append(self._error(camera, shift.describe(), dx, dy))
        return out

    def _error(self, camera: str, how: str, dx: float | None, dy: float | None) -> CameraMoved:
        bound = "" if self.bound_px is None else f" (bound {self.bound_px:g} px)"
        return CameraMoved(
            f"camera {camera!r} moved since calibration: {how}{bound}; its calibration "
            "and the targets taught with it are invalid until the cell is re-calibrated "
            "and they are taught again",
            camera=camera,
            dx_px=dx,
            dy_px=dy,
            bound_px=self.bound_px,
        )

    def _moved_since(self, cameras: list[str], t: float) -> tuple[str, str] | None:
        """The first of ``cameras`` recorded moved at or after time ``t`` (Unix s), and how."""
        for camera, (_cal, dx, dy, at) in self.moves().items():
            if camera in cameras and at >= t:
                if dx is None or dy is None:
                    return camera, "its background no longer matched its reference"
                return camera, f"its image shifted by {math.hypot(dx, dy):.1f} px"
        return None

    def require_calibration(self) -> None:
        """Raise ``CameraMoved`` when the active calibration uses a camera recorded moved
        after it was made."""
        rec = self.store.active_calibration()
        if rec is None:
            return
        hit = self._moved_since(rec.cameras, rec.created_at)
        if hit is not None:
            raise self._error(hit[0], hit[1], None, None)

    def require_target(self, rec: TargetRecord) -> None:
        """Raise ``CameraMoved`` for a target taught with a camera recorded moved since."""
        hit = self._moved_since(rec.cameras, rec.created_at)
        if hit is not None:
            raise CameraMoved(
                f"target {rec.name!r} was taught before camera {hit[0]!r} moved ({hit[1]}); "
                "re-calibrate if not done yet, then teach it again",
                name=rec.name,
                camera=hit[0],
            )
