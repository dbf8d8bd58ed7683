"""How high a camera looks down on the table, from the dice it sees: no camera pose needed.

A die's top face is a square lying on the table. Under weak perspective a camera whose
line of sight meets the table at elevation ``e`` (0° edge-on, 90° straight down) maps the
table plane to the image by a rotation, a uniform scale, and a squash by ``sin e`` across
the line of sight. The top face's image is a parallelogram whose edge matrix ``M = [a b]``
(two adjacent edges, px) has singular values ``k·(1, sin e)``: so ``sin e = σ₂/σ₁``,
whatever the die's yaw, the camera's distance or its roll.

The dice finder (:func:`cell.vision.dice.find_dice`) needs the camera within
[:data:`MIN_ELEVATION_DEG`, :data:`MAX_ELEVATION_DEG`]: ``cell bench dice-elevation``
measures its detection rate and top-face centre error against the elevation (README,
"Camera elevation"). Below, a die's top face is a sliver a few pixels tall and its centre
is lost in the side faces; above, the side faces (and the vertical edge that gives a
stacked die's height) vanish and the marker, which is vertical, is seen edge-on.

Pure: numpy only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from cell.core.types import DiceDetection, FloatArray

__all__ = [
    "ELEVATION_CODES",
    "ESTIMATE_TOL_DEG",
    "MAX_ELEVATION_DEG",
    "MIN_ELEVATION_DEG",
    "CameraElevation",
    "camera_elevation",
    "camera_elevation_deg",
    "elevation_warnings",
    "face_is_coherent",
    "top_face_elevation_deg",
]

MIN_ELEVATION_DEG: Final = 15.0
"""The lowest camera elevation (deg) at which the dice finder finds every die, its top-face
centre within 1 px in the median (measured: ``cell bench dice-elevation``)."""
MAX_ELEVATION_DEG: Final = 75.0
"""The highest camera elevation (deg) measured; the finder still finds every die there.
Above it the vertical marker (and a stacked die's vertical edge) is seen nearly edge-on."""
INCOHERENT_LOW_BELOW_DEG: Final = 50.0
"""Below this estimate, a camera most of whose faces are incoherent looks along the table."""
ELEVATION_CODES: Final = frozenset(
    {"CAMERA_ELEVATION_LOW", "CAMERA_ELEVATION_HIGH", "DICE_NOT_SEEN"}
)
"""The codes of :func:`elevation_warnings`' findings."""
ESTIMATE_TOL_DEG: Final = 3.0
"""The spread (deg) of a camera's estimated elevation over dice yaws near the bounds."""


def top_face_elevation_deg(corners: FloatArray) -> float | None:
    """The elevation (deg, 0..90) of the camera above the table, from the image of one
    die's top face: ``corners`` 4×2 px, in order around the face. ``None`` for a degenerate
    face (not 4 finite corners, or zero size)."""
    fit = _face(corners)
    return None if fit is None else fit[0]


def _face(corners: FloatArray) -> tuple[float, float] | None:
    """(elevation deg, σ₁ px) of a top face's image: σ₁ is the die's edge in px."""
    c = np.asarray(corners, dtype=float)
    if c.shape != (4, 2) or not np.all(np.isfinite(c)):
        return None
    # the parallelogram's two edge directions, each the mean of its two opposite edges
    a = ((c[1] - c[0]) + (c[2] - c[3])) / 2.0
    b = ((c[3] - c[0]) + (c[2] - c[1])) / 2.0
    s = np.linalg.svd(np.column_stack([a, b]), compute_uv=False)
    if s[0] <= 1e-9:
        return None
    return math.degrees(math.asin(min(1.0, float(s[1] / s[0])))), float(s[0])


def face_is_coherent(die: DiceDetection) -> bool:
    """Whether a detection's top face agrees with its silhouette, so that its elevation can
    be trusted.

    A cube of edge σ₁ px seen at elevation e has a silhouette of area
    ``σ₁²·(sin e + f·cos e)``, f in [1, √2] by its yaw.
    A camera looking along the table loses the top face, and the finder reads a side face
    (nearly square, so a high elevation) whose silhouette is far too small for it.
    """
    fit = _face(die.corners)
    if fit is None:
        return False
    el, edge = fit
    e = math.radians(el)
    least = edge**2 * (math.sin(e) + math.cos(e))
    most = edge**2 * (math.sin(e) + math.sqrt(2.0) * math.cos(e))
    return (1.0 - COHERENCE_TOL) * least <= die.area_px <= (1.0 + COHERENCE_TOL) * most


COHERENCE_TOL: Final = 0.12
"""How much smaller (fraction) than a cube's least silhouette a die's may be and still
count as coherent (antialiasing and the finder's edge offset shrink it)."""


@dataclass(frozen=True)
class CameraElevation:
    """What one camera's dice say about its elevation.

    Attributes:
        elevation_deg: the median over the coherent faces, or None when there are none.
        seen: how many dice the camera sees.
        coherent: how many of them have a top face that agrees with their silhouette.
    """

    elevation_deg: float | None
    seen: int
    coherent: int


def camera_elevation(dice: Sequence[DiceDetection]) -> CameraElevation:
    """A camera's elevation from the dice it sees (:func:`face_is_coherent` ones only)."""
    good = [d for d in dice if face_is_coherent(d)]
    values = [e for d in good if (e := top_face_elevation_deg(d.corners)) is not None]
    return CameraElevation(
        float(np.median(values)) if values else None, seen=len(dice), coherent=len(values)
    )


def camera_elevation_deg(dice: Sequence[DiceDetection]) -> float | None:
    """A camera's elevation (deg): the median of :func:`top_face_elevation_deg` over the
    dice whose faces are coherent; ``None`` when there are none."""
    return camera_elevation(dice).elevation_deg


def elevation_warnings(
    dice_by_camera: Mapping[str, Sequence[DiceDetection]],
    low_deg: float = MIN_ELEVATION_DEG - ESTIMATE_TOL_DEG,
    high_deg: float = MAX_ELEVATION_DEG + ESTIMATE_TOL_DEG,
) -> list[dict[str, Any]]:
    """Calibration's findings about the cameras' elevations (code, message, details).

    ``CAMERA_ELEVATION_LOW`` for a camera whose estimated elevation is below ``low_deg``,
    or most of whose dice show no coherent top face (it looks along the table), or that
    sees fewer than half the dice another camera sees;
    ``CAMERA_ELEVATION_HIGH`` above ``high_deg``; ``DICE_NOT_SEEN`` for a camera that sees
    no die while another camera does. A cell where no camera sees a die gets no finding:
    it may not handle dice at all. The defaults allow the estimate's spread
    (:data:`ESTIMATE_TOL_DEG`) around the range the finder needs.
    """
    out: list[dict[str, Any]] = []
    most = max((len(d) for d in dice_by_camera.values()), default=0)
    any_seen = most > 0
    need = f"{MIN_ELEVATION_DEG:.0f}°..{MAX_ELEVATION_DEG:.0f}°"
    for cam, dice in dice_by_camera.items():
        est = camera_elevation(dice)
        el = est.elevation_deg
        details: dict[str, Any] = {
            "camera": cam,
            "elevation_deg": None if el is None else round(el, 1),
            "dice_seen": est.seen,
            "coherent_faces": est.coherent,
            "range_deg": [MIN_ELEVATION_DEG, MAX_ELEVATION_DEG],
        }
        if est.seen == 0:
            if any_seen:
                out.append(
                    {
                        "code": "DICE_NOT_SEEN",
                        "message": f"camera {cam!r} sees no die that other cameras see; "
                        f"the dice finder needs the camera {need} above the table",
                        "details": details,
                    }
                )
        elif (
            el is None
            or el < low_deg
            # a low camera loses the top faces; a high one sees them square (coherence
            # fades there as the sides vanish, so it alone says nothing)
            or (2 * est.coherent < est.seen and el < INCOHERENT_LOW_BELOW_DEG)
            or 2 * est.seen < most
        ):
            about = "edge-on" if el is None else f"from about {el:.0f}° above it"
            out.append(
                {
                    "code": "CAMERA_ELEVATION_LOW",
                    "message": f"camera {cam!r} sees the dice's top faces {about} "
                    f"({est.coherent} of {est.seen} faces readable); the dice finder needs "
                    f"the camera {need} above the table: raise it",
                    "details": details,
                }
            )
        elif el > high_deg:
            out.append(
                {
                    "code": "CAMERA_ELEVATION_HIGH",
                    "message": f"camera {cam!r} looks down on the table from about "
                    f"{el:.0f}°; the approach needs the camera {need} above the table (the "
                    "dice's sides and the vertical marker are seen nearly edge-on): lower it",
                    "details": details,
                }
            )
    return out
