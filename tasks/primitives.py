"""Motion primitives after the thesis's §4.4, on a running cell.

The thesis's pseudo-code for one approach to a die::

    10 J = do_testmovements
    20 object = vision_find_gripper
    30 dice = vision_find_dice
    40 affinetrans = determine_affine_transformation(object, dice)
    50 time = 10s
    60 move(object, affinetrans, time, J)

is, here, :class:`Primitives` over a :class:`~cell.runtime.coordinator.CellRuntime`. Each
primitive runs inside the runtime through its ``*_now`` methods, under the job's motion
lock, so the servo loop's safety supervisor (limits, halt, watchdogs) guards every one.

Teach-by-showing at a die (§3.2, eq. 3.8). The operator taught once, per camera, the
marker's dots M_g at a grasp and that die's image: its top-face centre c₀, corners and
vertical edge. Eq. 3.8 composes the die's image motion with the gripper's. It holds for
the die's *translation* (and depth, its scale): a translation of the tool moves every point
rigidly attached to it, the marker's dots and the held die's top, by the same image shift
under weak perspective. It does not hold for the die's *rotation*: the die's top face is
horizontal and the marker vertical, so a yaw of the die turns its top-face image but
foreshortens the marker's. So:

1. translation, by moves that keep the tool's orientation in the world: the servo holds
   the marker's taught *look*, and a die 0.6 m from the taught one is seen along a line of
   sight turned ~12°, so the tool would turn and tilt with it (grasps 8-12 mm off). Near a
   die the job moves along :data:`HOLD_DIRECTIONS` instead, the joint directions that
   translate the tool without turning it (from which axes of the arm are parallel, no
   length), with J giving how each moves the images (:meth:`Primitives.hold_align`). The
   job first takes the taught grasp's orientation by servoing back to the taught look;
2. where the held die is: with the orientation kept, the die's centre is the marker's
   centre plus an offset fixed in each camera's frame, so its image follows from the
   marker's centre and scale alone, with the parallax of a point ~6 cm behind the marker:
   it moves ~2 % less in the image (:func:`translated_point`; weak perspective missed it
   by 2 px, 7 mm, at a die 0.45 m from the taught one). The ratio κ of that depth to the
   marker's is measured at the teaching from the marker's weak-perspective frame
   (:func:`depth_ratios`) in each camera turned to the marker's line of sight
   (:func:`sight_homography`), with the camera's focal length (:func:`focal_px`, a prior):
   :func:`carried_point`;
3. the aim: the die's centre (its silhouette's centroid), raised by its vertical edges for
   the hover via points (Fig. 4.15): approach high, hover, measure again, descend;
4. rotation: the die's yaw relative to the taught die, modulo 90°, in its own plane, from
   the 2×2 linear part of the map between the two top-face images (a conjugate of a planar
   rotation, trace 2·cosθ; of the 4 cyclic corner correspondences the one with the
   smallest |θ|): :func:`relative_yaw`, plus the turn of the line of sight between the two
   dice (:func:`sight_azimuth`: the tool kept its world orientation, so the image angle
   alone is off by that turn). It is applied through the flange joint (J6) at the grasp
   height, which leaves the tool centre point in place.

Units: pixels, radians, seconds. Camera order: the active calibration's.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel

from cell.core import control, jacobian
from cell.core.errors import (
    GraspFailed,
    KeepOut,
    LimitViolation,
    ObjectNotFound,
    TargetUnknown,
    TargetUnreachable,
)
from cell.core.safety import check_joint_target
from cell.core.types import FloatArray
from cell.runtime.coordinator import CellRuntime
from cell.runtime.dice_view import Die, DieView

__all__ = [
    "GraspReport",
    "MoveReport",
    "PlacedReport",
    "Primitives",
    "TaughtGrasp",
    "apply_homography",
    "camera_die_turn",
    "carried_point",
    "depth_ratios",
    "die_turn",
    "face_yaw",
    "grasp_goal",
    "held_point",
    "marker_basis",
    "marker_scale",
    "mean_quarter",
    "plausible_edge",
    "relative_yaw",
    "sight_homography",
    "tool_offset",
    "translated_point",
    "wrap_quarter",
]

ProgressFn = Callable[..., None]

# The steepest camera pitch (rad) :func:`plausible_edge` allows for: the verticals' tilt
# at an image point grows with it.
_MAX_PITCH = math.radians(40.0)
HOVER_EDGES = 2.0  # the hover via point: this many die edges above the grasp
YAW_JOINT = 5  # J6, the flange joint: turns the tool about its own (vertical) axis
# Joint directions (6, 3) that translate the tool without turning it, for an arm of the
# IRB2000's family (J1 vertical; J2, J3 and J5 about parallel horizontal axes; J6 along the
# tool) with the tool pointing down and J4 at 0: the tilt is q2 + q3 + q5 and the turn about
# the vertical q1 − q6, so (dq1 = dq6), (dq2 = −dq5) and (dq3 = −dq5) keep both. Only the
# axes' parallelism, no length: the cell stays uncalibrated, and J (measured) says how each
# direction moves the images. Moves along them hold the tool's world orientation exactly,
# however rough J is far from where it was measured; the servo instead holds the marker's
# taught look, which turns and tilts the tool with the line of sight.
HOLD_DIRECTIONS: FloatArray = np.array(
    [[1, 0, 0, 0, 0, 1], [0, 1, 0, 0, -1, 0], [0, 0, 1, 0, -1, 0]], dtype=float
).T
STILL_FRAMES = 5  # an alignment measures the marker as the mean of this many frames
HOLD_TOL_PX = 0.25  # an orientation-holding alignment stops within this (px, worst camera)
HOLD_MAX_STEP_RAD = math.radians(20.0)  # a longer first-order step is cut to this
_NO_TURN_RAD = math.radians(0.2)  # a smaller turn is not worth a jog
MAX_JOINT_STEP_RAD = math.radians(50.0)  # beyond this, J's linear prediction is not trusted
# A via point's settle (s), against control.settle_s at the goal: the segment after it
# starts from wherever the servo stands, so it needs no precision of its own.
VIA_SETTLE_S = 0.5


class MoveReport(BaseModel):
    """One servo move of a job: its final residual and how long it took."""

    step: str
    die: str | None
    residual_px: float
    duration_s: float
    state: str


class GraspReport(BaseModel):
    """One grasp: the die aimed at and what the gripper holds (the cell's label)."""

    die: str
    holding: str | None
    closed: bool


class PlacedReport(BaseModel):
    """One die put down: level 0 is on the place, level n on the n-th die."""

    die: str
    level: int


@dataclass(frozen=True)
class TaughtGrasp:
    """A grasp taught by showing at a die: per camera the marker's dots M_g (4, 2) and the
    die's top-face centre c₀ (2,), corners (4, 2), vertical edge (2,) and top area, px."""

    name: str
    cameras: list[str]
    marker: FloatArray  # (k, 4, 2)
    center: FloatArray  # (k, 2)
    corners: FloatArray  # (k, 4, 2)
    edge: FloatArray  # (k, 2), top corner to bottom corner (down)

    @classmethod
    def load(cls, rt: CellRuntime, name: str) -> TaughtGrasp:
        """The grasp target ``name``, in the active calibration's camera order.

        Raises:
            TargetUnknown: no such target, or it was not taught at a die.
            CameraMoved: it was taught before one of its cameras moved.
        """
        rec = rt.store.get_target(name)
        if rec is None:
            raise TargetUnknown(f"there is no taught target named {name!r}", name=name)
        rt.camera_guard.require_target(rec)  # CAMERA_MOVED: taught before a camera moved
        if rec.object is None or rec.object.get("kind") != "dice":
            raise TargetUnknown(
                f"target {name!r} was not taught at a die: teach it with "
                '{"name": ..., "object": "dice"} at a grasp pose',
                name=name,
            )
        cams = rt.active_calibration().cameras
        missing = [c for c in cams if c not in rec.cameras or c not in rec.object["views"]]
        if missing:
            raise TargetUnknown(
                f"target {name!r} has no image from camera(s) {', '.join(missing)}",
                name=name,
                cameras=missing,
            )
        views = rec.object["views"]
        pts = np.asarray(rec.points, dtype=float)
        return cls(
            name=name,
            cameras=cams,
            marker=np.stack([pts[rec.cameras.index(c)] for c in cams]),
            center=np.array(
                [views[c].get("centroid", views[c]["center"]) for c in cams], dtype=float
            ),
            corners=np.array([views[c]["corners"] for c in cams], dtype=float),
            edge=np.array([views[c]["edge"] for c in cams], dtype=float),
        )


# --- the geometry (pure) ----------------------------------------------------------------


def _affine(src: FloatArray, dst: FloatArray) -> FloatArray:
    """The least-squares 2-D affine map (3×3) taking points ``src`` (N, 2) to ``dst``."""
    a = np.column_stack([src, np.ones(len(src))])
    sol, *_ = np.linalg.lstsq(a, dst, rcond=None)
    m = np.eye(3)
    m[:2, :] = sol.T
    return m


def held_point(taught: FloatArray, center0: FloatArray, marker: FloatArray) -> FloatArray:
    """Where the held die's top-face centre appears (2,) px, for a marker image (4, 2).

    The taught die's top centre ``center0`` carried by the affine map from the taught
    marker image ``taught`` to ``marker``: exact for the part of the offset in the marker's
    plane; the part along the marker's normal (the fingers are behind the plate) is
    carried only by the map's translation and scale.
    """
    m = _affine(taught, marker)
    out: FloatArray = m[:2, :2] @ center0 + m[:2, 2]
    return out


def grasp_goal(
    taught: FloatArray, center0: FloatArray, aim: FloatArray, scale: float
) -> FloatArray:
    """The marker image (4, 2) px that puts the held die's top centre at ``aim`` (2,),
    the taught image shifted there and scaled by ``scale`` about it (depth): eq. 3.8's
    translation and dilation, without its rotation."""
    out: FloatArray = aim + scale * (taught - center0)
    return out


def relative_yaw(corners0: FloatArray, corners: FloatArray) -> tuple[float, float]:
    """A die's yaw in its top-face plane relative to the taught die's, modulo 90° (rad),
    from their top-face images (4, 2) px, and the fit's residual (px).

    The 2×2 linear part L of the affine map from one top-face image to the other is a
    conjugate P·R(θ)·P⁻¹ of a rotation (times a scale): tr L / √det L = 2 cos θ and
    det(L/√det L − cos θ·I) = sin²θ, the sign of sin θ that of L₁₀ − L₀₁ (image axes, y
    down). Of the 4 cyclic corner correspondences the one with the smallest |θ| is taken.
    The angle is in image coordinates: a camera above the table sees a yaw that turns
    counter-clockwise from above as a negative angle.
    """
    best = (math.inf, math.inf)
    for k in range(4):
        dst = np.roll(corners, -k, axis=0)
        m = _affine(corners0, dst)
        lin = m[:2, :2]
        det = float(np.linalg.det(lin))
        if det <= 0:
            continue
        n = lin / math.sqrt(det)
        c = 0.5 * float(np.trace(n))
        s2 = float(np.linalg.det(n - c * np.eye(2)))
        s = math.copysign(math.sqrt(max(s2, 0.0)), float(n[1, 0] - n[0, 1]))
        theta = math.atan2(s, c)
        res = float(np.sqrt(np.mean(np.sum((corners0 @ m[:2, :2].T + m[:2, 2] - dst) ** 2, 1))))
        if abs(theta) < abs(best[0]):
            best = (theta, res)
    return best


def face_yaw(corners: FloatArray, edge: FloatArray | None = None) -> float:
    """The yaw (rad, modulo 90°, in [−45°, 45°)) of a horizontal square seen by a camera
    without roll, from its image ``corners`` (4, 2) px: counter-clockwise from above,
    from the image's right towards the camera's line of sight.

    Weak perspective: a corner at angle φ on the square's circumcircle of radius r is seen
    at (r·cos φ, −r·σ·sin φ) from the centre, σ the sine of the camera's elevation; the
    corners lie at φ = ψ + 45° + k·90°. For each ψ (0.25° steps) r and r·σ are linear
    least squares; the best fit is kept. The horizontal positions, which the elevation
    does not foreshorten, carry the yaw: a 4 cm top face seen 15° from the horizontal is
    13 px wide and 3 px tall, so a free 2×2 map of it (:func:`relative_yaw`) was 10° off.

    ``edge``: the image (2,) px of the die's vertical edge, where known. Off the image's
    centre a pitched camera sees the vertical tilted (the verticals meet at a vanishing
    point): 200 px to the side of a camera 15° down with f = 900 px, by 3.4°, which the
    fit above reads as a yaw. The corners are first turned so that the edge points
    straight down, into the frame of the die's own line of sight (:func:`plausible_edge`
    tells a misread edge from the perspective's tilt)."""
    d = np.asarray(corners, dtype=float) - np.mean(corners, axis=0)
    if edge is not None and float(np.hypot(edge[0], edge[1])) > 0.0:
        tilt = math.atan2(float(edge[0]), float(edge[1]))  # the edge's turn from image down
        c, s = math.cos(tilt), math.sin(tilt)
        d = d @ np.array([[c, -s], [s, c]]).T
    psi = np.radians(np.arange(-45.0, 45.0, 0.25))[:, None]  # (n, 1)
    best, best_err = 0.0, math.inf
    for shift in range(4):  # the corners in either order, from any one: the 8 labellings
        for sense in (1, -1):
            k = (shift + sense * np.arange(4)) % 4
            phi = psi + math.pi / 4 + (math.pi / 2) * k  # (n, 4)
            cs, sn = np.cos(phi), -np.sin(phi)
            r = (cs @ d[:, 0]) / np.sum(cs * cs, axis=1)
            rs = (sn @ d[:, 1]) / np.sum(sn * sn, axis=1)
            err = np.sum((d[:, 0] - r[:, None] * cs) ** 2 + (d[:, 1] - rs[:, None] * sn) ** 2, 1)
            err = np.where((r > 0) & (rs >= 0), err, np.inf)
            i = int(np.argmin(err))
            if float(err[i]) < best_err:
                best, best_err = float(psi[i, 0]), float(err[i])
    return best


def plausible_edge(
    edge: FloatArray | None, point: FloatArray, optics: tuple[float, FloatArray] | None
) -> FloatArray | None:
    """``edge`` (2,) px, a die's vertical edge seen at image ``point`` (2,) px, or None when
    its tilt cannot be the perspective's: a camera without roll looking down sees the
    verticals converge on a point below the image's centre, so an edge left of the centre
    leans right going down, by at most atan(|Δu|·tan(pitch)/f) for a pitch up to
    :data:`_MAX_PITCH` (plus 1 px). Without ``optics`` (focal px, principal point (2,) px)
    the edge is taken as it is. A misread hexagon's edge, leaning 21° the wrong way at an
    image's corner, turned a die's face by as much."""
    if edge is None or optics is None:
        return edge
    f, c = optics
    du = float(point[0] - c[0])
    length = float(np.hypot(edge[0], edge[1]))
    if length <= 0.0 or edge[1] <= 0.0:
        return None
    lean = float(edge[0])  # towards +x going down
    most = length * math.sin(math.atan(abs(du) * math.tan(_MAX_PITCH) / f)) + 1.0
    toward_centre = -lean if du > 0 else lean
    if toward_centre < -1.0 or abs(lean) > most:
        return None
    return edge


def wrap_quarter(angle: float) -> float:
    """``angle`` (rad) modulo 90°, in (−45°, 45°]: a die's yaw, which has a 90° symmetry."""
    out = math.remainder(angle, math.pi / 2)
    return math.pi / 4 if out <= -math.pi / 4 + 1e-12 else out


def mean_quarter(angles: Sequence[float], weights: Sequence[float]) -> float:
    """The weighted mean (rad, in (−45°, 45°]) of angles known modulo 90°: the argument of
    Σ w·e^{4iθ}, over 4. A plain mean of values wrapped apart (−44° and +44°, one die seen
    from two cameras) is 0°, 45° off; this one is ±45°."""
    z = sum(
        w * complex(math.cos(4.0 * a), math.sin(4.0 * a))
        for a, w in zip(angles, weights, strict=True)
    )
    if abs(z) == 0.0:
        return wrap_quarter(float(np.mean(angles)) if len(angles) else 0.0)
    return wrap_quarter(math.atan2(z.imag, z.real) / 4.0)


def camera_die_turn(
    view: DieView,
    corners0: FloatArray,
    center0: FloatArray,
    edge0: FloatArray | None,
    optics: tuple[float, FloatArray] | None,
) -> float:
    """One camera's estimate (rad, not wrapped) of the flange turn that squares the tool to
    the die in ``view`` as it was to the taught die (top-face ``corners0`` (4, 2), centre
    ``center0`` (2,), vertical edge ``edge0`` (2,) or None, px): the image angle between
    the two top faces, each read in its own line of sight's frame (:func:`face_yaw`),
    plus the turn of the line of sight between them (:func:`sight_azimuth`) where
    ``optics`` (focal length px, principal point (2,) px) is known and both edges are seen.

    Not wrapped, so that the sight-line term is added before the 90° ambiguity is resolved
    (:func:`mean_quarter`): a die seen at −44° from one camera and, 5° of sight-line later,
    at +41° from another, is one yaw."""
    # the image angle (negative for a counter-clockwise turn seen from above)
    tilt = plausible_edge(view.edge, view.centroid, optics)
    tilt0 = plausible_edge(edge0, center0, optics)
    theta = -math.remainder(face_yaw(view.corners, tilt) - face_yaw(corners0, tilt0), math.pi / 2)
    if optics is not None and view.edge is not None and edge0 is not None:
        f, c = optics
        a0 = sight_azimuth(center0, f, c, cos_elevation(corners0, edge0))
        a1 = sight_azimuth(view.centroid, f, c, cos_elevation(view.corners, view.edge))
        theta += a1 - a0
    return theta


def die_turn(
    views: Sequence[DieView],
    corners0: FloatArray,
    center0: FloatArray,
    edge0: FloatArray,
    optics: Sequence[tuple[float, FloatArray] | None],
) -> float:
    """The flange turn (rad, in (−45°, 45°]) that squares the tool to a die seen in
    ``views`` (one per camera) as it was to the taught die, whose top-face corners
    (k, 4, 2), centres (k, 2) and vertical edges (k, 2) px are given in the same camera
    order: each camera's :func:`camera_die_turn` (with that camera's ``optics``, or None),
    averaged modulo 90° by :func:`mean_quarter`, weighted by top-face area (a larger face
    is read more precisely). The same for either order of the cameras."""
    turns = [
        camera_die_turn(v, corners0[i], center0[i], edge0[i], optics[i])
        for i, v in enumerate(views)
    ]
    return mean_quarter(turns, [v.top_area_px for v in views])


def sight_azimuth(
    point: FloatArray, focal_px: float, centre: FloatArray, cos_elevation: float
) -> float:
    """The horizontal direction (rad, positive towards the image's right) of the line of
    sight through image point ``point`` (px), relative to the optical axis's, for a
    camera without roll; ``cos_elevation`` is the cosine of that line's angle below the
    horizontal (from the die's own image: :func:`cos_elevation`)."""
    d = np.array([(point[0] - centre[0]) / focal_px, (point[1] - centre[1]) / focal_px, 1.0])
    lateral = float(d[0] / np.linalg.norm(d))
    return math.asin(max(-1.0, min(1.0, lateral / max(cos_elevation, 1e-6))))


def cos_elevation(corners: FloatArray, edge: FloatArray) -> float:
    """Cosine of the angle below the horizontal at which a camera sees a die, from its
    top-face corners (4, 2) and vertical edge (2,) px: the top edges' horizontal image
    components are not foreshortened (s² = a_x² + b_x²), the vertical edge is, by cos."""
    a = corners[1] - corners[0]
    b = corners[3] - corners[0]
    side = math.hypot(float(a[0]), float(b[0]))
    return max(0.05, min(1.0, float(np.linalg.norm(edge)) / max(side, 1e-9)))


def marker_basis(layout: FloatArray, marker: FloatArray) -> FloatArray:
    """The images (2, 3) px per layout unit of the marker's three axes, for one camera:
    x (right) and y (down) in the plate, from the affine fit of the dot ``layout`` (4, 2) to
    the dots' image ``marker`` (4, 2), and z = x × y, the plate's normal (into it).

    Weak perspective: the 2×3 image of a frame's unit axes is s times two orthonormal rows
    of a rotation, so the third column follows from the first two, up to the sign that
    tells a plate seen from above from one seen from below; the cameras look down on the
    table, so the plate's downward axis points away from them (the camera's z component of
    layout y is positive). The normal is the part of the die's offset from the marker that
    the dots' affine map does not carry when the line of sight turns (the grasp was off by
    ~10 mm at a die 0.6 m from the taught one)."""
    ref = layout - layout.mean(axis=0)
    sol, *_ = np.linalg.lstsq(ref, marker - marker.mean(axis=0), rcond=None)
    lin = sol.T  # image = lin @ layout (centred)
    p, q = lin[0], lin[1]
    pp, qq, pq = float(p @ p), float(q @ q), float(p @ q)
    det = float(np.linalg.det(lin))
    t = 0.5 * (pp + qq + math.sqrt(max((pp + qq) ** 2 - 4.0 * det * det, 0.0)))
    c1 = math.sqrt(max(t - pp, 0.0))
    c2 = -pq / c1 if c1 > 1e-9 * math.sqrt(t) else math.sqrt(max(t - qq, 0.0))
    if c1 * lin[1, 0] - lin[0, 0] * c2 < 0:
        c1, c2 = -c1, -c2
    out: FloatArray = np.column_stack([lin, [c1, c2]])
    return out


def tool_offset(layout: FloatArray, marker: FloatArray, center: FloatArray) -> FloatArray:
    """The held die's centre relative to the marker's centroid (3,), in the marker's axes
    (:func:`marker_basis`, layout units), common to every camera: the least-squares fit of
    the taught images, marker (k, 4, 2) and the die's centre (k, 2)."""
    a = np.concatenate([marker_basis(layout, m) for m in marker])
    b = np.concatenate([center[i] - marker[i].mean(axis=0) for i in range(len(marker))])
    coef, *_ = np.linalg.lstsq(a, b, rcond=None)
    out: FloatArray = coef
    return out


def marker_scale(layout: FloatArray, marker: FloatArray) -> float:
    """The marker image's scale (px per layout unit): the larger singular value of the 2×2
    linear part of the affine fit of the dot ``layout`` (4, 2) to their image ``marker``
    (4, 2). Under weak perspective it is f/Z (Z the marker's depth in layout units) for any
    orientation of the plate: the direction along its axis of turn is not foreshortened."""
    ref = layout - layout.mean(axis=0)
    sol, *_ = np.linalg.lstsq(ref, marker - marker.mean(axis=0), rcond=None)
    return float(np.linalg.svd(sol, compute_uv=False)[0])


def depth_ratios(
    layout: FloatArray,
    marker: FloatArray,
    point: FloatArray,
    focal_px: Sequence[float | None],
) -> FloatArray:
    """κ = o_z / Z per camera (k,): how far along each camera's axis a point rigidly
    attached to the tool lies behind the marker's centroid, over the marker's depth, from
    the marker's images ``marker`` (k, 4, 2) px and the point's ``point`` (k, 2) px (two
    cameras or more) and the cameras' focal lengths (px); zeros (weak perspective) where
    a focal length is missing.

    The point's offset from the marker, in the plate's axes and common to the cameras, is
    :func:`tool_offset`; each camera's axis in the plate's axes is the cross product of the
    two rows of its weak-perspective basis (:func:`marker_basis`, a rotation's rows times
    the scale), and Z = f / s (:func:`marker_scale`), in layout units, which cancel. Under
    perspective this is within ~15 % (rms) of the true ratio; a 4-dot homography, exact
    without noise, is far worse with the dots' 0.05 px of noise."""
    k = len(marker)
    if any(not f for f in focal_px) or k < 2:
        return np.zeros(k)
    offset = tool_offset(layout, marker, point)
    out = []
    for m, f in zip(marker, focal_px, strict=True):
        basis = marker_basis(layout, m)
        axis = np.cross(basis[0] / np.linalg.norm(basis[0]), basis[1] / np.linalg.norm(basis[1]))
        out.append(float(axis @ offset) * marker_scale(layout, m) / float(f))  # type: ignore[arg-type]
    return np.array(out)


def sight_homography(about: FloatArray, focal_px: float, centre: FloatArray) -> FloatArray:
    """The image homography (3×3) of a pinhole camera turned about its centre so that the
    line of sight through ``about`` (2,) px becomes its optical axis (focal length and
    principal point ``centre`` (2,) px kept): K·R·K⁻¹.

    In the turned camera the marker is seen on its axis, where weak perspective holds
    best: seen 5° off the axis, the plate's affine image puts the camera's axis 5° off in
    the plate's frame too, and κ (:func:`depth_ratios`) 15 % off."""
    v = np.array([(about[0] - centre[0]) / focal_px, (about[1] - centre[1]) / focal_px, 1.0])
    v /= np.linalg.norm(v)
    axis = np.cross(v, [0.0, 0.0, 1.0])
    sin, cos = float(np.linalg.norm(axis)), float(v[2])
    rot = np.eye(3)
    if sin > 1e-12:
        k = axis / sin
        kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        rot = rot + sin * kx + (1.0 - cos) * kx @ kx
    intr = np.array([[focal_px, 0.0, centre[0]], [0.0, focal_px, centre[1]], [0.0, 0.0, 1.0]])
    out: FloatArray = intr @ rot @ np.linalg.inv(intr)
    return out


def apply_homography(h: FloatArray, points: FloatArray) -> FloatArray:
    """Points (..., 2) px mapped by the homography ``h`` (3×3)."""
    pts = np.asarray(points, dtype=float)
    flat = pts.reshape(-1, 2)
    q = np.column_stack([flat, np.ones(len(flat))]) @ h.T
    out: FloatArray = (q[:, :2] / q[:, 2:]).reshape(pts.shape)
    return out


def translated_point(
    layout: FloatArray,
    marker0: FloatArray,
    point0: FloatArray,
    kappa0: float,
    marker: FloatArray,
) -> FloatArray:
    """Where a point rigidly attached to the tool appears (2,) px after the tool has
    translated (its orientation kept) so that the marker's image went from ``marker0`` to
    ``marker`` (4, 2) px; ``point0`` (2,) is where it appeared with ``marker0``, and
    ``kappa0`` its :func:`depth_ratios` there.

    Perspective, exactly for the marker's centre: in the camera's frame the point is the
    marker's centre plus a constant offset o (the orientation is kept), so with u the
    image of the centre, ρ = Z₀/Z its scale against the first image and image coordinates
    about any origin, u_p − u = ρ·[(1 + κ₀)(u_p0 − u₀) − κ₀(u − u₀)] / (1 + κ₀ρ). The
    principal point cancels. The term in κ₀ is the parallax between the marker and the
    point behind it: a point 6 cm behind a marker at 2.8 m moves 2 % less in the image,
    2 px when the marker moves 100 px (7 mm at the die). Weak perspective (κ₀ = 0) misses
    it."""
    u0 = marker0.mean(axis=0)
    u = marker.mean(axis=0)
    rho = marker_scale(layout, marker) / marker_scale(layout, marker0)
    d = rho * ((1.0 + kappa0) * (point0 - u0) - kappa0 * (u - u0)) / (1.0 + kappa0 * rho)
    out: FloatArray = u + d
    return out


def carried_point(
    layout: FloatArray,
    marker0: FloatArray,
    point0: FloatArray,
    focal_px: Sequence[float | None],
    centre: FloatArray,
    marker: FloatArray,
) -> FloatArray:
    """Where a point rigidly attached to the tool appears now (k, 2) px, per camera, after
    a translation of the tool (its orientation kept) that took the marker's image from
    ``marker0`` to ``marker`` (k, 4, 2) px; ``point0`` (k, 2) is where it appeared with
    ``marker0``; the cameras' focal lengths (px) and principal points ``centre`` (k, 2).

    Per camera, in the camera turned to the marker's line of sight at ``marker0``
    (:func:`sight_homography`): the point carried with the parallax (:func:`translated_point`),
    its κ from the images at ``marker0`` (:func:`depth_ratios`). Without a focal length
    the image is not turned and κ = 0: weak perspective."""
    k = len(marker0)
    hs = [
        sight_homography(marker0[i].mean(axis=0), float(f), centre[i]) if f else np.eye(3)
        for i, f in enumerate(focal_px)
    ]
    m0 = np.stack([apply_homography(hs[i], marker0[i]) for i in range(k)])
    p0 = np.stack([apply_homography(hs[i], point0[i]) for i in range(k)])
    kappa = depth_ratios(layout, m0, p0, focal_px)
    out = []
    for i in range(k):
        p = translated_point(
            layout, m0[i], p0[i], float(kappa[i]), apply_homography(hs[i], marker[i])
        )
        out.append(apply_homography(np.asarray(np.linalg.inv(hs[i]), dtype=float), p))
    return np.stack(out)


def _up(die_edge: FloatArray) -> FloatArray:
    """The image of one die edge upwards (2,) px from its vertical edge (drawn downwards)."""
    out: FloatArray = -np.asarray(die_edge, dtype=float)
    return out


# --- the primitives -------------------------------------------------------------------------


class Primitives:
    """The §4.4 primitives on a running cell, inside a job (see the module docstring).

    Args:
        rt: the runtime; the job holds its motion lock.
        progress: the job's progress callback, ``progress(step, **details)``.
    """

    def __init__(self, rt: CellRuntime, progress: ProgressFn) -> None:
        self.rt = rt
        self.progress = progress
        self.moves: list[MoveReport] = []
        self.grasps: list[GraspReport] = []
        self.cameras = rt.active_calibration().cameras
        self.layout: FloatArray = np.asarray(rt.config.tracker.marker.dots, dtype=float)

    # 10 J = do_testmovements
    async def do_testmovements(self, *, fresh: bool = False) -> jacobian.JacobianEstimate:
        """The Jacobian J near where the robot stands: the active calibration's, or new test
        movements from here when ``fresh`` (the thesis calibrates before each task)."""
        if fresh:
            self.progress("do_testmovements")
            await self.rt.calibrate_now({})
        return self.rt.active_calibration().estimate

    # 20 object = vision_find_gripper
    async def find_gripper(self, frames: int = 1) -> FloatArray:
        """The marker's image now (k, 4, 2) px, in the calibration's camera order: the
        newest filtered points, or with ``frames`` > 1 the mean of that many new raw
        detections (the robot stands still): the held die's point is extrapolated ~50 px
        from the marker by the marker's scale, so the dots' 0.2 px noise becomes 0.2 px
        there, 2.5 mm along the line between two cameras 30° apart."""
        if frames <= 1:
            return await self.rt.stills.fresh_points(self.cameras)
        got = await self.rt.stills.collect(frames, self.cameras)
        return np.stack([np.mean(got[c], axis=0) for c in self.cameras])

    # 30 dice = vision_find_dice
    async def find_dice(self) -> list[Die]:
        """The dice the cameras see now, each matched across cameras, with the last
        unoccluded view of each."""
        await self.rt.look_for_dice()
        return self.rt.dice_view.dice()

    # 40 affinetrans = determine_affine_transformation(object, dice)
    def determine_affine_transformation(
        self,
        gripper: FloatArray,
        die: Die,
        grasp: TaughtGrasp,
        *,
        above_edges: float = 0.0,
    ) -> FloatArray:
        """The marker image (k, 4, 2) px that brings the held die's top centre onto
        ``die``'s top centre, raised by ``above_edges`` die edges: eq. 3.8's translation
        and scale (the die's image size against the taught die's), not its rotation.

        Raises:
            ObjectNotFound: a camera has no view of the die, or no vertical edge of it.
        """
        out = []
        for i, cam in enumerate(self.cameras):
            v = die.views.get(cam)
            if v is None or v.edge is None:
                raise ObjectNotFound(
                    f"{die.label} is not seen (or shows no side) in camera {cam}",
                    die=die.label,
                    cameras=[cam],
                )
            scale = float(np.linalg.norm(v.edge) / np.linalg.norm(grasp.edge[i]))
            aim = v.centroid + above_edges * _up(v.edge)
            out.append(grasp_goal(grasp.marker[i], grasp.center[i], aim, scale))
        del gripper  # the goal is absolute: the servo starts from wherever the gripper is
        return np.stack(out)

    def die_yaw(self, die: Die, grasp: TaughtGrasp, *, sight: bool = True) -> float:
        """The flange-joint turn (rad) that squares the gripper to ``die`` as it was to the
        taught die: the die's yaw relative to the taught die's, modulo 90°, in (−45°, 45°].

        Per camera, the top-face images give the yaw relative to the line of sight
        (:func:`camera_die_turn`, negative for a counter-clockwise turn seen from above, as
        a camera above the table sees it); the line of sight to the die is turned from
        the one to the taught die by the difference of their :func:`sight_azimuth`
        (perspective: a die 0.3 m to the side at 2.5 m is seen 7° from another side).
        The cameras' values are averaged modulo 90° (:func:`mean_quarter`), weighted by
        top-face area: a plain mean of one camera's −44° and another's +41° is 0°, 44°
        off. A turn of J6 by +x
        turns a tool pointing down by −x about the vertical, the same sense as the image
        angle, so the turn is the image angle plus the sight-line correction.
        """
        optics: list[tuple[float, FloatArray] | None] = []
        for cam in self.cameras:
            f = focal_px(self.rt, cam) if sight else None
            w, h = self.rt.cameras[cam].resolution
            optics.append(None if f is None else (f, np.array([(w - 1) / 2.0, (h - 1) / 2.0])))
        views = [die.views[cam] for cam in self.cameras]
        return die_turn(views, grasp.corners, grasp.center, grasp.edge, optics)

    async def check_reach(
        self,
        goal: FloatArray,
        what: str,
        *,
        held_at: tuple[TaughtGrasp, FloatArray] | None = None,
        start: FloatArray | None = None,
    ) -> None:
        """Refuse a goal before any motion towards it when the cell's own measurements say
        it is out of reach: the marker would leave a camera's image, or the joint motion
        J predicts (q + J⁺·ΔA) exceeds the joint limits or the range J can be trusted in.
        With ``held_at`` (the grasp, and where the held die's centre is to be seen, (k, 2)
        px), the motion predicted is the orientation-holding one that gets it there
        (:meth:`hold_align`'s first step, uncut). ``start``: the marker's image (k, 4, 2)
        px the motion starts from, the joints there predicted by J from where the robot
        stands; default, where it is now. A job's approach starts at the taught grasp: from
        above the tower, 0.7 m from the die, J predicted a 53° motion on scene c.

        Raises:
            TargetUnreachable: naming ``what`` and why.
        """
        rt = self.rt
        for i, cam in enumerate(self.cameras):
            w, h = rt.cameras[cam].resolution
            p = goal[i]
            if (p < 0).any() or (p[:, 0] > w - 1).any() or (p[:, 1] > h - 1).any():
                raise TargetUnreachable(
                    f"{what} is out of reach: the marker would leave camera {cam}'s image there",
                    camera=cam,
                )
        cal = rt.active_calibration()
        now = await self.find_gripper()
        marker = now if start is None else start
        q = (await rt.robot.state()).q
        if start is not None:  # where J puts the joints at the start
            q = q + cal.estimate.pinv @ (
                control.affine_pose(cal.reference, start) - control.affine_pose(cal.reference, now)
            )
        aim = control.affine_pose(cal.reference, goal)
        # J's first-order prediction
        dq = cal.estimate.pinv @ (aim - control.affine_pose(cal.reference, marker))
        if held_at is not None:
            grasp, point = held_at
            err = (point - self.held(grasp, marker)).reshape(-1)
            coef, *_ = np.linalg.lstsq(self.held_jacobian(grasp, marker), err, rcond=None)
            dq = HOLD_DIRECTIONS @ coef
        worst = float(np.max(np.abs(dq)))
        if worst > MAX_JOINT_STEP_RAD:
            raise TargetUnreachable(
                f"{what} is out of reach: J predicts a {math.degrees(worst):.0f}° joint motion, "
                f"beyond the {math.degrees(MAX_JOINT_STEP_RAD):.0f}° its calibration is "
                "trusted for",
                predicted_deg=[math.degrees(x) for x in dq],
            )
        try:
            check_joint_target(rt.limits, q + dq, what=what)
        except KeepOut:
            raise  # reachable, but forbidden: the operator's zone, not the arm's reach
        except LimitViolation as exc:
            raise TargetUnreachable(
                f"{what} is out of reach: {exc.message}",
                predicted_deg=[math.degrees(x) for x in q + dq],
            ) from exc

    # 60 move(object, affinetrans, time, J)
    async def move(
        self,
        gripper: FloatArray | None,
        affinetrans: FloatArray,
        time_s: float,
        j: jacobian.JacobianEstimate | None = None,
        *,
        via: Sequence[FloatArray] = (),
        step: str = "move",
        die: str | None = None,
    ) -> MoveReport:
        """Servo the marker from where it is (``gripper``, or its image now) through the
        ``via`` marker images to ``affinetrans`` (each (k, 4, 2) px), ``time_s`` per
        segment, on the active calibration's J (``j`` is the one it returns).

        Each segment is one servo move that settles on its via point before the next, for
        :data:`VIA_SETTLE_S` (the goal for ``control.settle_s``).
        Every goal goes as given, so each must be the image of a pose: a taught image, or
        one raised from a taught image by a straight lift (:meth:`up_from`), a translation
        of the tool, which moves every dot alike. The servo settles only on a goal that a
        motion reaches. Projected onto J's range from where the move starts (A_now +
        J·J⁺·ΔA), a goal is not one: on scene c (cameras 90° apart) the taught grasp,
        projected from home, moved 7 px down in one camera and 6 px up in the other, and
        the move above the place, projected from the die, timed out 7.1 px off."""
        del gripper, j  # the runtime measures the start itself, and servos on its own J
        report = None
        for k, goal in enumerate([*via, affinetrans]):
            name = step if k == len(via) else f"{step}:via{k}"
            self.progress(name, die=die)
            res = await self.rt.servo_points_now(
                goal,
                duration_s=time_s,
                profile="min_jerk",
                progress={},
                settle_s=VIA_SETTLE_S if k < len(via) else None,
            )
            report = MoveReport(
                step=name,
                die=die,
                residual_px=res.residual_px,
                duration_s=res.duration_s,
                state="succeeded",
            )
            self.moves.append(report)
        assert report is not None
        return report

    async def shift(self, delta: FloatArray, time_s: float, *, step: str, die: str | None) -> None:
        """Translate the marker's image by ``delta`` (k, 2) px from where it is now: a
        straight line of the tool (a pure translation moves every attached point alike)."""
        now = await self.find_gripper()
        await self.move(now, now + delta[:, None, :], time_s, step=step, die=die)

    async def turn(self, angle: float, *, die: str | None) -> None:
        """Turn the tool about its own axis by ``angle`` (rad) with the flange joint."""
        if abs(angle) < _NO_TURN_RAD:
            return
        self.progress("turn", die=die, angle_deg=math.degrees(angle))
        delta = [0.0] * 6
        delta[YAW_JOINT] = math.degrees(angle)
        await self.rt.jog_now(None, delta)

    async def grip(self, die: str) -> GraspReport:
        """Close the gripper on ``die``.

        Raises:
            GraspFailed: it closed on nothing (the report is kept).
        """
        self.progress("grip", die=die)
        try:
            res = await self.rt.grip_now(True)
        except GraspFailed:
            self.grasps.append(GraspReport(die=die, holding=None, closed=True))
            raise
        report = GraspReport(die=die, holding=die if res.holding else None, closed=res.closed)
        self.grasps.append(report)
        return report

    async def release(self) -> None:
        """Open the gripper."""
        self.progress("release")
        await self.rt.grip_now(False)

    async def wait(self, seconds: float) -> None:
        """Wait on the cell clock (s)."""
        self.progress("wait", seconds=seconds)
        await self.rt.wait_now(seconds)

    # --- composite: approach a die and grasp it ----------------------------------------

    def held(self, grasp: TaughtGrasp, marker: FloatArray) -> FloatArray:
        """Where the held die's centre appears now (k, 2) px, for the marker's image
        ``marker`` (k, 4, 2) px, while the tool keeps the taught grasp's orientation in the
        world (every move near a die does, :meth:`hold_align`): :func:`carried_point`, with
        each camera's focal length (:func:`focal_px`) and the image's centre."""
        focal = [focal_px(self.rt, cam) for cam in self.cameras]
        centre = np.array(
            [
                [(w - 1) / 2.0, (h - 1) / 2.0]
                for w, h in (self.rt.cameras[c].resolution for c in self.cameras)
            ]
        )
        return carried_point(self.layout, grasp.marker, grasp.center, focal, centre, marker)

    async def up(self, die: Die) -> FloatArray:
        """The image (k, 2) px of one of ``die``'s edges straight up, alike in every camera:
        the marker's downward axis (:func:`marker_basis`; the plate is vertical), scaled to
        the die's vertical edges averaged over the cameras. Each camera's edge alone is
        measured a little short, and not alike, so raised points built from them would be
        seen at different heights by the two cameras, a goal no motion meets."""
        return self.up_from(await self.find_gripper(), [edge_of(die, c) for c in self.cameras])

    def up_from(
        self,
        marker: FloatArray,
        edges: Sequence[FloatArray],
        to: FloatArray | None = None,
    ) -> FloatArray:
        """:meth:`up` for the marker's image ``marker`` (k, 4, 2) and a die's vertical
        edges ``edges`` (k × (2,)) px, seen together; drawn at the marker's image ``to``
        (k, 4, 2) px when given: the die's size in marker units, from where it was seen,
        along the marker's downward axis there. A die's edge drawn as measured elsewhere
        has the wrong length, and not alike in the cameras: a place 0.3 m from the die
        nearer one camera 90° from the other, a via point above it no motion meets."""
        down = np.stack([marker_basis(self.layout, m)[:, 1] for m in marker])
        ratio = np.mean([np.linalg.norm(e) / np.linalg.norm(down[i]) for i, e in enumerate(edges)])
        if to is not None:
            down = np.stack([marker_basis(self.layout, m)[:, 1] for m in to])
        out: FloatArray = -float(ratio) * down
        return out

    async def above(self, target: Die, edges: float) -> Callable[[list[Die]], FloatArray]:
        """The aim (k, 2) px ``edges`` die edges (:meth:`up`) above ``target``'s centre,
        from its view before the approach (the fingers hide part of it near the grasp)."""
        tops = np.stack([target.views[c].centroid for c in self.cameras])
        out: FloatArray = tops + edges * await self.up(target)

        def aim(dice: list[Die]) -> FloatArray:
            return out

        return aim

    def held_jacobian(self, grasp: TaughtGrasp, marker: FloatArray) -> FloatArray:
        """How the held die's top centre moves in the images (2k, 3) px/rad along the
        orientation-holding joint directions (:data:`HOLD_DIRECTIONS`), from J: each
        direction's predicted marker motion, carried to the held point."""
        cal = self.rt.active_calibration()
        now = control.affine_pose(cal.reference, marker)
        base = self.held(grasp, marker).reshape(-1)
        eps = 1e-3
        cols = []
        for n in HOLD_DIRECTIONS.T:
            moved = control.pose_points(cal.reference, now + eps * (cal.estimate.jacobian @ n))
            cols.append((self.held(grasp, moved).reshape(-1) - base) / eps)
        return np.stack(cols, axis=1)

    async def hold_align(
        self,
        grasp: TaughtGrasp,
        aim: Callable[[list[Die]], FloatArray],
        *,
        step: str,
        die: str | None,
        tries: int = 6,
        tol_px: float = HOLD_TOL_PX,
    ) -> float:
        """Bring the held die's top centre onto ``aim(dice)`` (k, 2) px, re-measured before
        each step, by joint moves along :data:`HOLD_DIRECTIONS`: a translation of the tool
        that keeps its world orientation (vertical, at the taught yaw). Each step is J's
        least-squares solution for the mismatch (4 equations with two cameras, 3 unknowns),
        cut to :data:`HOLD_MAX_STEP_RAD`, J's image gain refined by Broyden's update after
        each step (J was measured at the calibration pose); at most ``tries`` steps.
        Returns the mismatch left (px, worst camera), also recorded as the move's residual."""
        self.progress(step, die=die)
        t0 = self.rt.clock.now()
        worst = math.inf
        gain: FloatArray | None = None
        last: tuple[Any, Any] | None = None  # (held, coefficients) of the step
        for k in range(tries + 1):
            dice = await self.find_dice() if k else self.rt.dice_view.dice()
            marker = await self.find_gripper(STILL_FRAMES)
            held = self.held(grasp, marker).reshape(-1)
            if gain is None:
                gain = self.held_jacobian(grasp, marker)
            elif last is not None:
                # Broyden's update from the motion just seen: J was measured elsewhere
                dy, dc = held - last[0], last[1]
                gain = gain + np.outer(dy - gain @ dc, dc) / float(dc @ dc)
            err = aim(dice).reshape(-1) - held
            worst = float(np.max(np.linalg.norm(err.reshape(-1, 2), axis=1)))
            if worst <= tol_px or k == tries:
                break
            coef, *_ = np.linalg.lstsq(gain, err, rcond=None)
            big = float(np.max(np.abs(HOLD_DIRECTIONS @ coef)))
            if big > HOLD_MAX_STEP_RAD:
                coef = coef * (HOLD_MAX_STEP_RAD / big)
            last = (held, np.asarray(coef, dtype=float))
            await self.rt.jog_now(None, [math.degrees(x) for x in HOLD_DIRECTIONS @ coef])
        self.moves.append(
            MoveReport(
                step=step,
                die=die,
                residual_px=worst,
                duration_s=self.rt.clock.now() - t0,
                state="succeeded",
            )
        )
        return worst


def focal_px(rt: CellRuntime, camera: str) -> float | None:
    """The camera's focal length (px) from its configured model, where the camera's entry
    has one (a simulated camera's ``focal_px`` or ``fov_deg``): a datasheet figure, not a
    hand-eye calibration; None otherwise (the yaw then goes without the line-of-sight
    correction)."""
    for cfg in rt.config.cameras:
        if cfg.name == camera:
            focal = getattr(cfg, "focal_length_px", None)
            return float(focal()) if callable(focal) else None
    return None


def edge_of(die: Die, cam: str) -> FloatArray:
    e = die.views[cam].edge
    if e is None:
        raise ObjectNotFound(f"{die.label} shows no side in camera {cam}", die=die.label)
    return e
