"""The IRB 2000-class arm, its gripper and its marker: one parameter table, three views.

From :data:`IRB2000` this module derives

- the forward kinematics (:func:`forward_kinematics`), in plain numpy, so that tests can
  check the URDF that pybullet loads against the table;
- the URDF itself (:func:`urdf`), primitive shapes only;
- the marker's geometry (:func:`marker_layout`): trapezoid corners and dot centres.

Frames. World: z up, robot base at the origin, robot facing +x. Tool frame (the TCP,
between the finger pads): z along the approach direction (out of the flange), x along the
marker's normal, y = z × x. At the home pose the tool points down at the table and the
marker faces +x, towards cameras in front of the robot.

Joint conventions follow ABB's: J1 about the vertical (positive counter-clockwise seen
from above), J2 positive leaning forward, J3 positive lowering the forearm, J5 positive
bending the wrist down, J4 and J6 about the forearm and flange axes. All in rad here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np

from cell.core.types import FloatArray


@dataclass(frozen=True)
class ArmParameters:
    """The parameter table of the arm, gripper and marker. Lengths in m, angles in deg.

    Arm (ABB IRB 2000 public figures, see README "Simulated cell"):
        j2_height: J2 axis above the base (floor) plane.
        upper_arm: J2 axis to J3 axis, along the upper arm.
        elbow_offset: J3 axis to the forearm (J4) axis, perpendicular to the forearm.
        forearm: J3 to the wrist centre, along the forearm.
        wrist_to_flange: wrist centre to the flange face, along the J6 axis.
        limits_deg: (lower, upper) per joint.
        max_speed_deg_s: per-joint speed limits.
        max_accel_deg_s2: per-joint acceleration limits (not published; chosen, see README).
        home_deg: the home pose: tool down over the table, marker facing +x near
            (0.9, 0, 0.8).

    Gripper (our design, not ABB's):
        tool_length: flange face to the TCP, along the approach axis.
        body_size: gripper body (marker-normal depth, finger-direction width, length).
        finger_length, finger_thickness, finger_depth: finger boxes.
        max_opening: widest gap between the finger pads.

    Marker (thesis §3.7, Fig. 3.5):
        plate_size: (thickness, width, height) of the dark plate on the gripper body.
        plate_centre_z: plate centre along the approach axis, from the flange.
        trapezoid: (long side, short side, height) of the blue trapezoid.
        dot_diameter: red dot diameter.
        dot_margin: blue left around each dot, to the trapezoid's edges.
    """

    j2_height: float = 0.78
    upper_arm: float = 0.71
    elbow_offset: float = 0.125
    forearm: float = 0.85
    wrist_to_flange: float = 0.15
    limits_deg: tuple[tuple[float, ...], tuple[float, ...]] = (
        (-180.0, -100.0, -60.0, -200.0, -120.0, -200.0),
        (180.0, 100.0, 60.0, 200.0, 120.0, 200.0),
    )
    max_speed_deg_s: tuple[float, ...] = (150.0, 150.0, 150.0, 360.0, 360.0, 450.0)
    max_accel_deg_s2: tuple[float, ...] = (400.0, 400.0, 400.0, 1500.0, 1500.0, 2000.0)
    home_deg: tuple[float, ...] = (0.0, 12.0, 30.0, 0.0, 48.0, 0.0)

    tool_length: float = 0.17
    body_size: tuple[float, float, float] = (0.06, 0.10, 0.11)
    finger_length: float = 0.075
    finger_thickness: float = 0.012
    finger_depth: float = 0.03
    max_opening: float = 0.09

    plate_size: tuple[float, float, float] = (0.005, 0.14, 0.095)
    plate_centre_z: float = 0.06
    trapezoid: tuple[float, float, float] = (0.12, 0.08, 0.075)
    dot_diameter: float = 0.014
    dot_margin: float = 0.005

    @property
    def limits(self) -> tuple[FloatArray, FloatArray]:
        """(lower, upper) joint limits in rad."""
        return (np.radians(self.limits_deg[0]), np.radians(self.limits_deg[1]))

    @property
    def max_speed(self) -> FloatArray:
        """Per-joint speed limits in rad/s."""
        return np.radians(self.max_speed_deg_s)

    @property
    def max_accel(self) -> FloatArray:
        """Per-joint acceleration limits in rad/s²."""
        return np.radians(self.max_accel_deg_s2)

    @property
    def home(self) -> FloatArray:
        """The home pose in rad."""
        return np.radians(self.home_deg)

    @property
    def j4_position(self) -> float:
        """Where along the forearm the J4 bearing sits (m from J3); any value in the
        forearm gives the same kinematics, this one only places the link split."""
        return 0.30


IRB2000: Final = ArmParameters()

# The tool frame expressed in the flange (link 6) frame: approach z_t = flange x, marker
# normal x_t = flange z, y_t = z_t × x_t = −flange y.
R_FLANGE_TOOL: Final = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])


# --- small SE(3) helpers ---------------------------------------------------------------


def rot_x(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def transform(
    r: FloatArray | None = None, t: tuple[float, ...] | FloatArray = (0, 0, 0)
) -> FloatArray:
    """4×4 homogeneous transform from a 3×3 rotation and a translation (m)."""
    out = np.eye(4)
    if r is not None:
        out[:3, :3] = r
    out[:3, 3] = t
    return out


def rpy_from_matrix(r: FloatArray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (fixed axes x, y, z: R = Rz(yaw)·Ry(pitch)·Rx(roll)), in rad."""
    pitch = math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0]))
    if abs(math.cos(pitch)) < 1e-9:  # gimbal lock: put everything into yaw
        return (0.0, pitch, math.atan2(-r[0, 1], r[1, 1]))
    return (math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0]))


# --- kinematics ----------------------------------------------------------------------


def joint_frames(q: FloatArray, params: ArmParameters = IRB2000) -> list[FloatArray]:
    """World poses (4×4) after each joint's rotation, J1..J6, then the flange and the TCP.

    The chain, read straight off the parameter table:
    ``Rz(q1) · T(0,0,j2_height) · Ry(q2) · T(0,0,upper_arm) · Ry(q3) ·
    T(forearm,0,elbow_offset) · Rx(q4) · Ry(q5) · T(wrist_to_flange,0,0) · Rx(q6)``, then the
    fixed flange-to-tool rotation and ``T(0,0,tool_length)``.
    """
    q = np.asarray(q, dtype=float)
    if q.shape != (6,):
        raise ValueError(f"q must have 6 joint angles, got shape {q.shape}")
    p = params
    frames = []
    t = transform(rot_z(q[0]))
    frames.append(t)
    t = t @ transform(rot_y(q[1]), (0.0, 0.0, p.j2_height))
    frames.append(t)
    t = t @ transform(rot_y(q[2]), (0.0, 0.0, p.upper_arm))
    frames.append(t)
    t = t @ transform(rot_x(q[3]), (p.j4_position, 0.0, p.elbow_offset))
    frames.append(t)
    t = t @ transform(rot_y(q[4]), (p.forearm - p.j4_position, 0.0, 0.0))
    frames.append(t)
    t = t @ transform(rot_x(q[5]), (p.wrist_to_flange, 0.0, 0.0))
    frames.append(t)
    flange = t @ transform(R_FLANGE_TOOL)
    frames.append(flange)
    frames.append(flange @ transform(None, (0.0, 0.0, p.tool_length)))
    return frames


def forward_kinematics(q: FloatArray, params: ArmParameters = IRB2000) -> FloatArray:
    """The tool (TCP) pose in the world, 4×4, for joint angles ``q`` (rad).

    Computed from the parameter table alone, independently of pybullet.
    """
    return joint_frames(q, params)[-1]


def wrist_centre(q: FloatArray, params: ArmParameters = IRB2000) -> FloatArray:
    """The wrist centre (intersection of J4, J5 and J6 axes) in world coordinates, m."""
    return joint_frames(q, params)[4][:3, 3]


def pose_error(t_a: FloatArray, t_b: FloatArray) -> FloatArray:
    """6-vector (position m, rotation vector rad) taking pose ``t_a`` to ``t_b``, in world axes."""
    dp = t_b[:3, 3] - t_a[:3, 3]
    r = t_b[:3, :3] @ t_a[:3, :3].T
    angle = math.acos(max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0)))
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    n = np.linalg.norm(axis)
    if n < 1e-12:
        if angle < 1e-6:
            return np.concatenate([dp, np.zeros(3)])
        # 180°: the axis is the eigenvector of r for eigenvalue 1
        w, v = np.linalg.eigh((r + r.T) / 2.0)
        return np.concatenate([dp, v[:, np.argmax(w)] * angle])
    return np.concatenate([dp, axis / n * angle])


def inverse_kinematics(
    target: FloatArray,
    q0: FloatArray | None = None,
    params: ArmParameters = IRB2000,
    tol: float = 1e-9,
    max_iter: int = 100,
) -> FloatArray:
    """Joint angles (rad) that put the TCP at ``target`` (4×4), by damped Gauss-Newton.

    For tests and scene set-up only: the controller never uses the arm's kinematics.
    Starts from ``q0`` (default: home) and stays within the joint limits. Raises
    ``ValueError`` when the pose is not reached to 0.01 mm and 0.001°.
    """
    q = (params.home if q0 is None else np.asarray(q0, dtype=float)).copy()
    lo, hi = params.limits
    for _ in range(max_iter):
        e = pose_error(forward_kinematics(q, params), target)
        if float(e @ e) < tol**2:
            break
        jac = np.empty((6, 6))
        h = 1e-7
        for i in range(6):
            dq = np.zeros(6)
            dq[i] = h
            jac[:, i] = -pose_error(forward_kinematics(q + dq, params), target) + e
        jac /= h
        lam = 1e-6
        step = np.linalg.solve(jac.T @ jac + lam * np.eye(6), jac.T @ e)
        q = np.clip(q + step, lo, hi)
    e = pose_error(forward_kinematics(q, params), target)
    if np.linalg.norm(e[:3]) > 1e-5 or np.linalg.norm(e[3:]) > math.radians(1e-3):
        raise ValueError("inverse_kinematics: the pose is out of reach within the joint limits")
    return q


# --- marker ---------------------------------------------------------------------------


@dataclass(frozen=True)
class MarkerLayout:
    """The marker drawn on the plate, in the marker's own 2-D frame (m).

    ``u`` points to the viewer's right and ``v`` up, when the marker is seen from the front
    with its long side on top. Dots are in the tracker's order: 0 upper-left,
    1 upper-right, 2 lower-right, 3 lower-left; the trapezoid's corners in the same order.
    """

    corners_uv: FloatArray  # 4×2
    dots_uv: FloatArray  # 4×2
    dot_radius: float


def _inset(poly: FloatArray, d: float) -> FloatArray:
    """Corners of a convex clockwise polygon (in u right, v up) moved inwards by ``d``."""
    n = len(poly)
    lines = []
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        t = (b - a) / np.linalg.norm(b - a)
        normal = np.array([-t[1], t[0]])  # left of the edge; clockwise in (u, v) → outside
        normal = -normal
        lines.append((normal, float(normal @ a) + d))
    out = np.empty_like(poly)
    for i in range(n):
        (n1, c1), (n2, c2) = lines[i - 1], lines[i]
        out[i] = np.linalg.solve(np.array([n1, n2]), np.array([c1, c2]))
    return out


def marker_layout(params: ArmParameters = IRB2000) -> MarkerLayout:
    """Trapezoid corners and dot centres; dots inset so each is ringed by blue."""
    top, bottom, height = params.trapezoid
    corners = np.array(
        [
            [-top / 2, height / 2],
            [top / 2, height / 2],
            [bottom / 2, -height / 2],
            [-bottom / 2, -height / 2],
        ]
    )
    r = params.dot_diameter / 2
    dots = _inset(corners, r + params.dot_margin)
    return MarkerLayout(corners_uv=corners, dots_uv=dots, dot_radius=r)


def plate_front_offset(params: ArmParameters = IRB2000) -> FloatArray:
    """The centre of the plate's front face in the tool-at-flange frame (gripper body link)."""
    return np.array([params.body_size[0] / 2 + params.plate_size[0], 0.0, params.plate_centre_z])


def marker_frame_in_flange_tool(params: ArmParameters = IRB2000) -> FloatArray:
    """The marker frame (x right = u, y up = v, z = outward normal) in the gripper body frame.

    The gripper body frame has the tool axes with its origin at the flange. The marker's
    normal is the tool's +x; its "up" (towards the long side) is −z_t, towards the flange;
    its "right" is (−normal) × up = −y_t.
    """
    r = np.column_stack([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    return transform(r, plate_front_offset(params))


def marker_points_tool(params: ArmParameters = IRB2000) -> FloatArray:
    """The 4 dot centres (4×3, m) in the TCP frame, in the tracker's order."""
    layout = marker_layout(params)
    m = marker_frame_in_flange_tool(params)
    pts = np.column_stack([layout.dots_uv, np.zeros(4), np.ones(4)]) @ m.T
    pts[:, 2] -= params.tool_length
    return pts[:, :3]


# --- URDF -----------------------------------------------------------------------------

ABB_ORANGE: Final = (0.93, 0.45, 0.08, 1.0)
DARK_GREY: Final = (0.18, 0.18, 0.19, 1.0)
STEEL: Final = (0.55, 0.56, 0.58, 1.0)
PLATE_COLOUR: Final = (0.10, 0.10, 0.11, 1.0)

ARM_JOINTS: Final = ("j1", "j2", "j3", "j4", "j5", "j6")
FINGER_JOINTS: Final = ("finger_left", "finger_right")


def _fmt(v: tuple[float, ...] | FloatArray) -> str:
    return " ".join(f"{float(x):.12g}" for x in v)


def _material(rgba: tuple[float, ...]) -> str:
    name = "rgba_" + "_".join(f"{round(c * 255):d}" for c in rgba)
    return f'<material name="{name}"><color rgba="{_fmt(rgba)}"/></material>'


def _box(size: tuple[float, ...], xyz: tuple[float, ...], rgba: tuple[float, ...]) -> str:
    geom = f'<geometry><box size="{_fmt(size)}"/></geometry>'
    origin = f'<origin xyz="{_fmt(xyz)}" rpy="0 0 0"/>'
    return f"<visual>{origin}{geom}{_material(rgba)}</visual><collision>{origin}{geom}</collision>"


def _link(name: str, mass: float, body: str, com: tuple[float, ...] = (0, 0, 0)) -> str:
    i = max(mass * 0.01, 1e-6)  # nominal inertia: the arm is driven kinematically
    inertial = (
        f'<inertial><origin xyz="{_fmt(com)}"/><mass value="{mass:.6g}"/>'
        f'<inertia ixx="{i:.6g}" iyy="{i:.6g}" izz="{i:.6g}" ixy="0" ixz="0" iyz="0"/></inertial>'
    )
    return f'<link name="{name}">{inertial}{body}</link>'


def _joint(
    name: str,
    kind: str,
    parent: str,
    child: str,
    xyz: tuple[float, ...] | FloatArray,
    rpy: tuple[float, ...] = (0, 0, 0),
    axis: tuple[float, ...] = (0, 0, 1),
    limit: tuple[float, float, float] | None = None,
) -> str:
    lim = ""
    if limit is not None:
        lo, hi, v = limit
        lim = f'<limit lower="{lo:.9g}" upper="{hi:.9g}" effort="1000" velocity="{v:.9g}"/>'
    ax = f'<axis xyz="{_fmt(axis)}"/>' if kind != "fixed" else ""
    return (
        f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>{ax}{lim}</joint>'
    )


# The robot's base housing under the turning shoulder: size and centre (m, base frame, the
# world's at the origin). It does not turn with axis 1, so the static layer draws it.
BASE_HOUSING: Final = ((0.44, 0.44, 0.45), (0.0, 0.0, 0.425))


def urdf(params: ArmParameters = IRB2000) -> str:
    """The URDF of arm, gripper and marker plate, generated from ``params``.

    Primitive shapes only. Joint origins are exactly the offsets of
    :func:`joint_frames`, so pybullet's link poses match :func:`forward_kinematics`.
    Links: base, link1..link6, gripper (tool axes, origin at the flange), plate,
    finger_left, finger_right, tcp.
    """
    p = params
    lo, hi = p.limits
    vmax = p.max_speed
    o, g = ABB_ORANGE, DARK_GREY
    j4 = p.j4_position
    parts = [
        '<?xml version="1.0"?><robot name="irb2000_class">',
        # Boxes only: the TinyRenderer's cost grows with each triangle's screen bounding
        # box, and pybullet's tessellated cylinders are many long slivers.
        # The pedestal and the base housing (BASE_HOUSING), which axis 1 does not turn,
        # are drawn by the cell's static layer; the base link is bare.
        _link("base", 200.0, ""),
        _link("link1", 150.0, _box((0.30, 0.50, 0.26), (0, 0, p.j2_height - 0.05), o)),
        _link(
            "link2",
            60.0,
            _box((0.15, 0.12, p.upper_arm + 0.22), (0, 0.31, p.upper_arm / 2), o),
            com=(0, 0.31, p.upper_arm / 2),
        ),
        _link(
            "link3",
            40.0,
            _box((0.26, 0.50, 0.24), (0, 0.12, 0.06), o)
            + _box((j4 + 0.30, 0.20, 0.18), ((j4 - 0.30) / 2, 0.0, p.elbow_offset), o),
        ),
        _link(
            "link4",
            15.0,
            _box((p.forearm - j4 - 0.08, 0.13, 0.13), ((p.forearm - j4 - 0.08) / 2, 0, 0), o),
            com=((p.forearm - j4) / 2, 0, 0),
        ),
        _link(
            "link5",
            5.0,
            _box((0.14, 0.12, 0.12), (0.0, 0, 0), o)
            + _box(
                (p.wrist_to_flange - 0.09, 0.08, 0.08),
                (0.07 + (p.wrist_to_flange - 0.09) / 2 - 0.0, 0, 0),
                g,
            ),
        ),
        _link("link6", 1.0, _box((0.02, 0.09, 0.09), (-0.01, 0, 0), STEEL)),
    ]
    bx, by, bz = p.body_size
    fl, ft, fd = p.finger_length, p.finger_thickness, p.finger_depth
    px, py, pz = p.plate_size
    parts += [
        _link("gripper", 2.0, _box((bx, by, bz), (0, 0, bz / 2), g)),
        _link("plate", 0.1, _box((px, py, pz), (0, 0, 0), PLATE_COLOUR)),
        _link("finger_left", 0.2, _box((fd, ft, fl), (0, ft / 2, fl / 2), STEEL)),
        _link("finger_right", 0.2, _box((fd, ft, fl), (0, -ft / 2, fl / 2), STEEL)),
        _link("tcp", 0.001, ""),
    ]
    joints = [
        _joint(
            "j1",
            "revolute",
            "base",
            "link1",
            (0, 0, 0),
            axis=(0, 0, 1),
            limit=(lo[0], hi[0], vmax[0]),
        ),
        _joint(
            "j2",
            "revolute",
            "link1",
            "link2",
            (0, 0, p.j2_height),
            axis=(0, 1, 0),
            limit=(lo[1], hi[1], vmax[1]),
        ),
        _joint(
            "j3",
            "revolute",
            "link2",
            "link3",
            (0, 0, p.upper_arm),
            axis=(0, 1, 0),
            limit=(lo[2], hi[2], vmax[2]),
        ),
        _joint(
            "j4",
            "revolute",
            "link3",
            "link4",
            (j4, 0, p.elbow_offset),
            axis=(1, 0, 0),
            limit=(lo[3], hi[3], vmax[3]),
        ),
        _joint(
            "j5",
            "revolute",
            "link4",
            "link5",
            (p.forearm - j4, 0, 0),
            axis=(0, 1, 0),
            limit=(lo[4], hi[4], vmax[4]),
        ),
        _joint(
            "j6",
            "revolute",
            "link5",
            "link6",
            (p.wrist_to_flange, 0, 0),
            axis=(1, 0, 0),
            limit=(lo[5], hi[5], vmax[5]),
        ),
        # The plate hangs from the flange, ahead of the gripper body, so that its link
        # comes first and the TinyRenderer draws it (and its decals) before the body
        # behind it: the depth test then skips the hidden body instead of shading it.
        _joint(
            "plate",
            "fixed",
            "link6",
            "plate",
            R_FLANGE_TOOL @ (plate_front_offset(p) - np.array([px / 2, 0.0, 0.0])),
            rpy=rpy_from_matrix(R_FLANGE_TOOL),
        ),
        _joint(
            "flange", "fixed", "link6", "gripper", (0, 0, 0), rpy=rpy_from_matrix(R_FLANGE_TOOL)
        ),
        _joint(
            "finger_left",
            "prismatic",
            "gripper",
            "finger_left",
            (0, 0, bz),
            axis=(0, 1, 0),
            limit=(0.0, p.max_opening / 2, 0.2),
        ),
        _joint(
            "finger_right",
            "prismatic",
            "gripper",
            "finger_right",
            (0, 0, bz),
            axis=(0, -1, 0),
            limit=(0.0, p.max_opening / 2, 0.2),
        ),
        _joint("tcp", "fixed", "gripper", "tcp", (0, 0, p.tool_length)),
    ]
    parts += joints
    parts.append("</robot>")
    return "\n".join(parts) + "\n"
