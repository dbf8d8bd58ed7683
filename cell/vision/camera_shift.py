"""Has a camera moved since calibration? Its static background, compared with a reference.

A camera that was bumped sees the marker where it would be had the arm moved: the servo
then reaches its image goal at the wrong place with a residual near zero. Calibration
keeps each camera's background (:func:`reference_image`: grayscale, at most
:data:`REFERENCE_WIDTH` px wide); :func:`measure_shift` says how far the image has slid
since, in full-resolution px.

The arm is in the image and moves, and the dice move between jobs, so a whole-image
method (phase correlation) is pulled towards their motion: on the simulated cell, with
the arm 25° away from its calibration pose, ``cv2.phaseCorrelate`` (Hanning window)
misreads a still camera by up to 0.7 px and a 5 px bump by up to 1.5 px, even with the
changed regions masked. Features do better: ORB corners matched both ways, each match a
displacement, and the shift is the displacement that most matches agree on (within
:data:`AGREE_PX`), averaged over those. The arm's and the dice's matches disagree and drop
out, whatever pose the arm is in; no mask is needed. On the same scenes this reads a
still camera within 0.03 px and a 5 px bump within 0.25 px (README, "A camera moved").

It measures a translation of the image: a pan or tilt bump (the usual knock), f·θ px for
θ rad. A roll about the optical axis or a change of zoom shifts the image by different
amounts across it; the matches then agree less, and too few in agreement
(:data:`MIN_AGREEING`) is reported as a moved camera too: better a refusal than a silent
misplacement. A frame with too few features to compare at all (:data:`MIN_FEATURES`: a
covered lens, darkness) is not called moved: the camera cannot be vouched for, and the
marker tracker meets that case (``MARKER_NOT_VISIBLE``) without invalidating anything.

Pure: numpy and OpenCV, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import cv2
import numpy as np
from numpy.typing import NDArray

from cell.core.types import FloatArray, Image

__all__ = [
    "AGREE_PX",
    "MIN_AGREEING",
    "MIN_FEATURES",
    "REFERENCE_WIDTH",
    "BackgroundReference",
    "CameraShift",
    "measure_shift",
    "reference_image",
]

#: The widest reference kept (px); wider cameras are downscaled to this.
REFERENCE_WIDTH: Final = 640
#: Matches within this distance (reference px) of each other agree on the shift.
AGREE_PX: Final = 1.5
#: Fewer matches in agreement than this: the background cannot vouch for the camera.
MIN_AGREEING: Final = 12
#: A frame with fewer features than this shows too little to compare (a covered lens,
#: darkness): it is not called moved; the tracker meets it (MARKER_NOT_VISIBLE).
MIN_FEATURES: Final = 2 * MIN_AGREEING
_FEATURES: Final = 1000

Gray = NDArray[np.uint8]


@dataclass(frozen=True)
class CameraShift:
    """How far a camera's image slid from its reference.

    Attributes:
        dx_px, dy_px: the shift of the current image against the reference, in the
            camera's full-resolution px (+x right, +y down); NaN when not found.
        matches: features matched both ways between the two images.
        agreeing: the matches that agree on the shift.
        features: the features found in the current image.
    """

    dx_px: float
    dy_px: float
    matches: int
    agreeing: int
    features: int

    @property
    def blind(self) -> bool:
        """Whether the current image shows too little to compare (fewer than
        :data:`MIN_FEATURES` features: a covered lens, darkness)."""
        return self.features < MIN_FEATURES

    @property
    def found(self) -> bool:
        """Whether enough matches agree for the shift to be trusted."""
        return self.agreeing >= MIN_AGREEING

    @property
    def shift_px(self) -> float:
        """The shift's length (px); inf when not found."""
        return math.hypot(self.dx_px, self.dy_px) if self.found else math.inf

    def moved(self, bound_px: float) -> bool:
        """Whether the camera counts as moved: shifted beyond ``bound_px`` (px), or its
        view, rich enough to compare, no longer recognisable against its reference."""
        if self.blind:
            return False
        return not self.found or self.shift_px > bound_px

    def describe(self) -> str:
        """The shift in words, for an operator."""
        if self.blind:
            return f"its image shows too little to compare ({self.features} features)"
        if not self.found:
            return (
                f"its background no longer matches the calibration's reference "
                f"({self.agreeing} of {self.matches} matched features agree, "
                f"{MIN_AGREEING} needed)"
            )
        return f"its image shifted by {self.shift_px:.1f} px ({self.dx_px:+.1f}, {self.dy_px:+.1f})"


def reference_image(image: Image) -> Gray:
    """The background reference of a camera image (H×W×3 BGR, or H×W gray, uint8): gray,
    downscaled (area-averaged) to at most :data:`REFERENCE_WIDTH` px wide."""
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    h, w = gray.shape
    if w <= REFERENCE_WIDTH:
        return np.ascontiguousarray(gray, dtype=np.uint8)
    size = (REFERENCE_WIDTH, max(1, round(h * REFERENCE_WIDTH / w)))
    return np.asarray(cv2.resize(gray, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)


@dataclass(frozen=True)
class BackgroundReference:
    """A reference image (:func:`reference_image`) and its ORB features, found once.

    Attributes:
        image: the gray reference, at most :data:`REFERENCE_WIDTH` px wide.
        points: the features' positions (N×2, reference px).
        descriptors: their ORB descriptors (N×32 uint8), None when none were found.
    """

    image: Gray
    points: FloatArray
    descriptors: NDArray[np.uint8] | None

    @classmethod
    def of(cls, reference: Gray) -> BackgroundReference:
        """The features of ``reference`` (a :func:`reference_image`)."""
        points, descriptors = _features(reference)
        return cls(reference, points, descriptors)


def _features(gray: Gray) -> tuple[FloatArray, NDArray[np.uint8] | None]:
    keys, found = cv2.ORB.create(_FEATURES).detectAndCompute(gray, None)
    points = np.array([k.pt for k in keys], dtype=np.float64).reshape(-1, 2)
    return points, None if found is None else np.asarray(found, dtype=np.uint8)


def measure_shift(reference: Gray | BackgroundReference, image: Image) -> CameraShift:
    """The shift of ``image`` (the camera's current full-resolution frame) against its
    ``reference`` (:func:`reference_image` of a frame at calibration, or its
    :class:`BackgroundReference`), in full-resolution px. The two must be of the same
    camera: the reference's width sets the scale."""
    ref = (
        reference
        if isinstance(reference, BackgroundReference)
        else BackgroundReference.of(reference)
    )
    current = reference_image(image)
    scale = image.shape[1] / current.shape[1]  # full-resolution px per reference px
    if current.shape != ref.image.shape:
        return CameraShift(math.nan, math.nan, 0, 0, 0)  # another resolution: not comparable
    points, descriptors = _features(current)
    n = len(points)
    if ref.descriptors is None or descriptors is None:
        return CameraShift(math.nan, math.nan, 0, 0, n)
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(ref.descriptors, descriptors)
    if not pairs:
        return CameraShift(math.nan, math.nan, 0, 0, n)
    ia = np.array([m.queryIdx for m in pairs])
    ib = np.array([m.trainIdx for m in pairs])
    d: FloatArray = points[ib] - ref.points[ia]
    agree, shift = _consensus(d)
    if agree < MIN_AGREEING:
        return CameraShift(math.nan, math.nan, len(pairs), agree, n)
    return CameraShift(float(shift[0] * scale), float(shift[1] * scale), len(pairs), agree, n)


def _consensus(d: FloatArray) -> tuple[int, FloatArray]:
    """The displacement most of ``d`` (N×2, px) agree on within :data:`AGREE_PX`: how many
    agree, and their mean. Every displacement is tried as the centre (N is a few hundred)."""
    diff = d[:, None, :] - d[None, :, :]
    close = np.einsum("ijk,ijk->ij", diff, diff) <= AGREE_PX**2
    best = int(np.argmax(close.sum(axis=1)))
    members = close[best]
    # re-centre on the group's mean once, so the group is the one around the consensus
    off = d - d[members].mean(axis=0)
    members = np.einsum("ij,ij->i", off, off) <= AGREE_PX**2
    mean: FloatArray = d[members].mean(axis=0)
    return int(members.sum()), mean
