"""The pybullet bodies of the simulated cell: room, table, arm, marker decals and objects.

Each builder takes the pybullet client id and passes it to every call, so several worlds
live side by side in one process. The order in which bodies are made is the order in
which the TinyRenderer draws them, so :func:`drivers.sim.rendering.build_scene` calls
these builders in one fixed order for every world (the render workers' included).
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass, field
from typing import Any, Final, Literal

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from cell.core.types import FloatArray
from drivers.sim import model
from drivers.sim.config import ObjectConfig, PlaceConfig, TableConfig

DICE_DENSITY: Final = 700.0  # kg/m³, wood
CLUTTER_DENSITY: Final = 300.0

_FLOOR_RGBA: Final = (0.32, 0.33, 0.34, 1.0)
_WALL_RGBA: Final = (0.55, 0.55, 0.52, 1.0)
_BLUE: Final = (0.05, 0.15, 1.0, 1.0)
_RED: Final = (1.0, 0.05, 0.05, 1.0)
TRAPEZOID_LIFT: Final = 0.0006
"""How far (m) the trapezoid decal sits in front of the plate, so depth keeps them apart."""
DOT_LIFT: Final = 0.0012
"""How far (m) the dot decals sit in front of the plate (in front of the trapezoid too)."""


def pose(pos: Any, orn: Any) -> FloatArray:
    """4×4 transform from a pybullet position (m) and xyzw quaternion."""
    t = np.eye(4)
    t[:3, :3] = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
    t[:3, 3] = pos
    return t


def quat(r: FloatArray) -> list[float]:
    """xyzw quaternion (pybullet's order) of a rotation matrix."""
    return [float(v) for v in Rotation.from_matrix(r).as_quat()]


@dataclass
class SimObject:
    """A dice or a piece of clutter: a free rigid box."""

    name: str
    kind: Literal["dice", "clutter"]
    body: int
    size: tuple[float, float, float]
    color: tuple[float, float, float]


@dataclass
class RobotBody:
    """The arm loaded from its URDF: the body id and its joint and link indices."""

    body: int
    links: dict[str, int]  # link name -> pybullet link index
    arm: list[int]  # the six arm joints, J1..J6
    fingers: list[int]  # the two finger joints
    visual_links: list[int]  # the links with something to draw

    @property
    def driven(self) -> list[int]:
        """The joints the simulation sets: the arm's, then the fingers'."""
        return self.arm + self.fingers


@dataclass
class Marker:
    """The thesis's marker as decals that follow the gripper plate (see rendering).

    ``state`` says where the decals stand: ``dirty`` (the plate moved since they were
    placed), ``clean`` (on the plate, un-jittered) or ``noisy`` (jittered for a camera).
    """

    trapezoid: int
    dots: list[int]
    trapezoid_verts: FloatArray  # 4×3, marker frame, m
    dot_radius: float  # m
    dots_uv: FloatArray  # 4×2, the dots' centres in the marker plane, m
    plate_marker: FloatArray  # 4×4, the marker frame in the plate link's frame
    state: Literal["dirty", "clean", "noisy"] = "dirty"


@dataclass
class StaticLayer:
    """Bodies that never move: drawn once into each camera's backdrop, then hidden."""

    visuals: list[int] = field(default_factory=list)
    table: int = -1
    pads: dict[str, int] = field(default_factory=dict)  # place name -> its pad's body


@dataclass
class Bodies:
    """Every body of one world, and the poses read from pybullet."""

    cid: int
    static: StaticLayer
    marker: Marker
    robot: RobotBody
    objects: dict[str, SimObject]  # in scene order

    def link_pose(self, link: str) -> FloatArray:
        """A robot link's pose (4×4, world) as pybullet has it now."""
        s = p.getLinkState(
            self.robot.body,
            self.robot.links[link],
            computeForwardKinematics=1,
            physicsClientId=self.cid,
        )
        return pose(s[4], s[5])

    def body_pose(self, body: int) -> FloatArray:
        """A body's base pose (4×4, world)."""
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=self.cid)
        return pose(pos, orn)

    def marker_pose(self) -> FloatArray:
        """The marker frame (4×4, world): the plate's pose times the marker's offset."""
        return self.link_pose("plate") @ self.marker.plate_marker


def _static_box(
    cid: int,
    layer: StaticLayer,
    half: tuple[float, float, float],
    pos: tuple[float, float, float],
    rgba: tuple[float, ...],
    collide: bool = True,
) -> int:
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=cid)
    col = (
        p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid) if collide else -1
    )
    body = int(p.createMultiBody(0.0, col, vis, basePosition=pos, physicsClientId=cid))
    layer.visuals.append(body)
    return body


def build_static(cid: int, table: TableConfig, places: list[PlaceConfig]) -> StaticLayer:
    """The floor, the wall, the robot's pedestal and base housing, the table with its legs
    and the pads."""
    layer = StaticLayer()
    _static_box(cid, layer, (6.0, 6.0, 0.05), (0.0, 0.0, -0.05), _FLOOR_RGBA)
    _static_box(cid, layer, (0.05, 6.0, 2.0), (-2.0, 0.0, 2.0), _WALL_RGBA, collide=False)
    # the robot's pedestal never moves: it belongs to the static layer
    _static_box(cid, layer, (0.30, 0.30, 0.10), (0.0, 0.0, 0.10), model.DARK_GREY, collide=False)
    size, centre = model.BASE_HOUSING
    half = (size[0] / 2, size[1] / 2, size[2] / 2)
    _static_box(cid, layer, half, centre, model.ABB_ORANGE, collide=False)
    (cx, cy), (sx, sy), h = table.position, table.size_m, table.height_m
    rgba = (*table.color, 1.0)
    thick = 0.04
    layer.table = _static_box(
        cid, layer, (sx / 2, sy / 2, thick / 2), (cx, cy, h - thick / 2), rgba
    )
    leg = 0.03
    for ex in (-1, 1):
        for ey in (-1, 1):
            pos = (cx + ex * (sx / 2 - leg), cy + ey * (sy / 2 - leg), (h - thick) / 2)
            _static_box(cid, layer, (leg, leg, (h - thick) / 2), pos, rgba, collide=False)
    for place in places:
        layer.pads[place.name] = build_pad(cid, layer, place)
    return layer


def build_pad(cid: int, layer: StaticLayer, place: PlaceConfig) -> int:
    """A place's pad: a thin fixed box on the table; dice put down on it rest on it."""
    half = (place.size_m[0] / 2, place.size_m[1] / 2, place.thickness_m / 2)
    vis = p.createVisualShape(
        p.GEOM_BOX, halfExtents=half, rgbaColor=(*place.color, 1.0), physicsClientId=cid
    )
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
    x, y, z = place.position
    orn = p.getQuaternionFromEuler([0.0, 0.0, math.radians(place.yaw_deg)])
    body = int(
        p.createMultiBody(
            0.0,
            col,
            vis,
            basePosition=(x, y, z + place.thickness_m / 2),
            baseOrientation=orn,
            physicsClientId=cid,
        )
    )
    # the dice's own contact parameters, so a die put down on the pad grips it like wood
    p.changeDynamics(body, -1, lateralFriction=0.8, restitution=0.0, physicsClientId=cid)
    layer.visuals.append(body)
    return body


def hide(cid: int, layer: StaticLayer) -> None:
    """Make the static layer invisible to the renderer; physics still collides with it."""
    for body in layer.visuals:
        rgba = p.getVisualShapeData(body, physicsClientId=cid)[0][7]
        p.changeVisualShape(body, -1, rgbaColor=[*rgba[:3], 0.0], physicsClientId=cid)


def build_marker(cid: int, params: model.ArmParameters) -> Marker:
    """The trapezoid and dots as flat meshes (placed on the plate by the renderer)."""
    lay = model.marker_layout(params)
    c = lay.corners_uv
    verts = [[float(c[i, 0]), float(c[i, 1]), TRAPEZOID_LIFT] for i in (0, 1, 2, 3)]
    n = 32
    ang = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    disc = [[0.0, 0.0, DOT_LIFT]] + [
        [lay.dot_radius * math.cos(a), lay.dot_radius * math.sin(a), DOT_LIFT] for a in ang
    ]
    idx: list[int] = []
    for i in range(n):
        idx += [0, 1 + i, 1 + (i + 1) % n]
    dots = []
    for _ in range(4):
        dvis = p.createVisualShape(
            p.GEOM_MESH,
            vertices=disc,
            indices=idx,
            rgbaColor=_RED,
            normals=[[0.0, 0.0, 1.0]] * len(disc),
            physicsClientId=cid,
        )
        dots.append(int(p.createMultiBody(0.0, -1, dvis, physicsClientId=cid)))
    # counter-clockwise seen from the front (+z of the marker frame)
    vis = p.createVisualShape(
        p.GEOM_MESH,
        vertices=verts,
        indices=[0, 3, 2, 0, 2, 1],
        rgbaColor=_BLUE,
        normals=[[0.0, 0.0, 1.0]] * 4,
        physicsClientId=cid,
    )
    trapezoid = int(p.createMultiBody(0.0, -1, vis, physicsClientId=cid))
    gripper_plate = model.transform(
        None, model.plate_front_offset(params) - np.array([params.plate_size[0] / 2, 0, 0])
    )
    return Marker(
        trapezoid=trapezoid,
        dots=dots,
        trapezoid_verts=np.array(verts),
        dot_radius=float(lay.dot_radius),
        dots_uv=lay.dots_uv,
        plate_marker=np.linalg.inv(gripper_plate) @ model.marker_frame_in_flange_tool(params),
    )


def load_robot(cid: int, params: model.ArmParameters) -> RobotBody:
    """The arm from the URDF the parameter table describes, on a fixed base."""
    fd, name = tempfile.mkstemp(suffix=".urdf", prefix="irb2000_")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(model.urdf(params))
        body = int(p.loadURDF(name, useFixedBase=True, physicsClientId=cid))
    finally:
        os.unlink(name)
    links: dict[str, int] = {}
    joints: dict[str, int] = {}
    for i in range(p.getNumJoints(body, physicsClientId=cid)):
        info = p.getJointInfo(body, i, physicsClientId=cid)
        joints[info[1].decode()] = i
        links[info[12].decode()] = i
    visual = sorted({int(v[1]) for v in p.getVisualShapeData(body, physicsClientId=cid)})
    return RobotBody(
        body=body,
        links=links,
        arm=[joints[j] for j in model.ARM_JOINTS],
        fingers=[joints[j] for j in model.FINGER_JOINTS],
        visual_links=visual,
    )


def build_object(cid: int, obj: ObjectConfig) -> SimObject:
    """A dice or clutter box at its scene pose, with wood-like contact parameters."""
    half = [s / 2 for s in obj.size_m]
    rgba = (*obj.color, 1.0)
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=cid)
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
    density = DICE_DENSITY if obj.kind == "dice" else CLUTTER_DENSITY
    mass = density * float(np.prod(obj.size_m))
    orn = p.getQuaternionFromEuler([0.0, 0.0, math.radians(obj.yaw_deg)])
    body = int(
        p.createMultiBody(
            mass, col, vis, basePosition=obj.position, baseOrientation=orn, physicsClientId=cid
        )
    )
    p.changeDynamics(
        body,
        -1,
        lateralFriction=0.8,
        spinningFriction=0.001,
        rollingFriction=0.0001,
        restitution=0.0,
        physicsClientId=cid,
    )
    return SimObject(obj.name, obj.kind, body, obj.size_m, obj.color)
