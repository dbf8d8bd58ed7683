"""The simulated cameras: pybullet's TinyRenderer over a pre-rendered static layer.

Each camera's static layer (room, table, pedestal, base housing) is drawn once, when the
world is built (:func:`build_scene`), then hidden from the renderer. A frame draws only the
moving bodies (arm, marker decals, dice), and only inside the image window their bounding
boxes project to, then lays them over the static layer pixel by pixel by depth: the same
picture as drawing everything, at a fraction of the cost. Each marker dot's neighbourhood
is supersampled (``antialias``) because a real sensor integrates light over each pixel's
area.

The :class:`Renderer` is not locked: its world (:class:`~drivers.sim.world.SimCell`)
calls it under the world's lock, a render worker from its only thread.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Final

import cv2
import numpy as np
import numpy.typing as npt
import pybullet as p

from cell.core.errors import ConfigError
from cell.core.types import FloatArray, Image
from drivers.sim import bodies, model
from drivers.sim.bodies import DOT_LIFT, Bodies
from drivers.sim.config import CameraConfig, SceneConfig
from drivers.sim.optics import PinholeCamera

# Lighting for the TinyRenderer: a light above and in front of the robot.
_LIGHT: Final[dict[str, Any]] = {
    "lightDirection": [2.0, -0.6, 3.0],
    "lightColor": [1.0, 1.0, 1.0],
    "lightDistance": 6.0,
    "lightAmbientCoeff": 0.55,
    "lightDiffuseCoeff": 0.45,
    "lightSpecularCoeff": 0.0,
}
# The 8 corners of a box as (lo, hi) choices per axis: True takes the upper bound.
_BOX_CORNERS: Final = np.array(list(np.ndindex(2, 2, 2)), dtype=bool)


@dataclass
class CameraState:
    """One camera: its configuration, pinhole model, pybullet matrices, noise generator,
    static layer (BGR and depth) and the fault-injection cover."""

    config: CameraConfig
    pinhole: PinholeCamera
    view: list[float]
    projection: list[float]
    rng: np.random.Generator
    static_bgr: Image = field(default_factory=lambda: np.zeros((0, 0, 3), np.uint8))
    static_depth: npt.NDArray[np.float32] = field(
        default_factory=lambda: np.zeros((0, 0), np.float32)
    )
    covered: bool = False  # fault injection: the lens is covered, the image is black
    bump_px: tuple[float, float] | None = None  # fault injection: the camera was knocked


@dataclass
class MovingLayer:
    """A camera's moving layer: what the TinyRenderer drew of the moving bodies.

    ``bgr`` and ``depth`` cover the window whose top-left pixel is (``x0``, ``y0``) in
    the full image (possibly the whole image, possibly empty); outside it nothing moving
    is in view, so the static layer shows. ``patches`` are the supersampled dot
    neighbourhoods, each (x0, y0, image).
    """

    x0: int
    y0: int
    bgr: Image
    depth: npt.NDArray[np.float32]
    patches: list[tuple[int, int, Image]]


def tiny_render(
    cid: int, w: int, h: int, view: list[float], projection: list[float]
) -> tuple[Image, npt.NDArray[np.float32]]:
    """One TinyRenderer image of w×h px: BGR image and depth buffer."""
    _, _, rgba, depth, _ = p.getCameraImage(
        w,
        h,
        view,
        projection,
        renderer=p.ER_TINY_RENDERER,
        flags=p.ER_NO_SEGMENTATION_MASK,
        shadow=0,
        physicsClientId=cid,
        **_LIGHT,
    )
    bgr: Image = cv2.cvtColor(
        np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4), cv2.COLOR_RGBA2BGR
    ).astype(np.uint8, copy=False)
    return bgr, np.asarray(depth, dtype=np.float32).reshape(h, w)


def build_scene(
    cid: int, scene: SceneConfig, params: model.ArmParameters, seed: int
) -> tuple[Bodies, Renderer]:
    """Build the world's bodies and the cameras' static layers, in the one order that
    gives the same picture in every world built from ``scene`` and ``seed``.

    The static bodies first, drawn into every camera's backdrop and then hidden. The
    TinyRenderer draws bodies in the order they were made and shades every fragment that
    passes the depth test: decals before the plate, and dots before the trapezoid, let
    the depth test skip what they cover (the same picture, less work).
    """
    static = bodies.build_static(cid, scene.table, scene.places)
    cams: dict[str, CameraState] = {}
    for i, cfg in enumerate(scene.cameras):
        pin = cfg.pinhole()
        cam = CameraState(
            config=cfg,
            pinhole=pin,
            view=pin.view_matrix(),
            projection=pin.projection_matrix(),
            rng=np.random.default_rng([seed, i]),
        )
        w, h = (int(v) for v in cfg.resolution)
        cam.static_bgr, cam.static_depth = tiny_render(cid, w, h, cam.view, cam.projection)
        cams[cfg.name] = cam
    bodies.hide(cid, static)
    marker = bodies.build_marker(cid, params)
    robot = bodies.load_robot(cid, params)
    objects = {obj.name: bodies.build_object(cid, obj) for obj in scene.objects}
    world = Bodies(cid, static, marker, robot, objects)
    return world, Renderer(world, cams)


class Renderer:
    """Draws the cameras of one world; see the module docstring.

    Args:
        world: the bodies to draw.
        cameras: each camera's state, static layer rendered, in scene order.
    """

    def __init__(self, world: Bodies, cameras: dict[str, CameraState]) -> None:
        self.bodies = world
        self.cameras = cameras

    def camera(self, name: str) -> CameraState:
        """The camera ``name``; raises ``ConfigError`` for an unknown name."""
        try:
            return self.cameras[name]
        except KeyError:
            raise ConfigError(
                f"camera: no camera named {name!r}; cameras are {', '.join(self.cameras)}",
                key="camera",
                reason="unknown camera",
            ) from None

    # --- the marker decals --------------------------------------------------------

    def sync_marker(self, cam: CameraState | None) -> None:
        """Place the marker decals on the plate, jittered for ``cam`` when it has noise."""
        mk, cid = self.bodies.marker, self.bodies.cid
        noisy = cam is not None and cam.config.noise_px > 0.0
        if not noisy and mk.state == "clean":
            return
        m = self.bodies.marker_pose()
        orn = bodies.quat(m[:3, :3])
        p.resetBasePositionAndOrientation(mk.trapezoid, m[:3, 3].tolist(), orn, physicsClientId=cid)
        duv = np.zeros((4, 2))
        if noisy:
            assert cam is not None
            duv = self._dot_jitter(cam, m)
        uv = mk.dots_uv + duv
        centres = uv @ m[:3, :2].T + m[:3, 3]
        for i, body in enumerate(mk.dots):
            p.resetBasePositionAndOrientation(body, centres[i].tolist(), orn, physicsClientId=cid)
        mk.state = "noisy" if noisy else "clean"

    def _dot_jitter(self, cam: CameraState, m: FloatArray) -> FloatArray:
        """Marker-plane offsets (m) that move each dot's image by N(0, noise_px²) px."""
        pin = cam.pinhole
        dots_uv = self.bodies.marker.dots_uv
        d_px = cam.rng.normal(0.0, cam.config.noise_px, size=(4, 2))
        pc = pin.to_camera(dots_uv @ m[:3, :2].T + m[:3, 3])
        x, y, z = pc[:, 0], pc[:, 1], np.maximum(pc[:, 2], 1e-6)
        # d(pixel)/d(camera point) per dot, then per m of (u, v) on the marker plane
        d_proj = np.zeros((4, 2, 3))
        k = pin.focal_px / z
        d_proj[:, 0, 0] = d_proj[:, 1, 1] = k
        d_proj[:, 0, 2] = k * (-x / z)
        d_proj[:, 1, 2] = k * (-y / z)
        jac = d_proj @ (pin.world_to_camera[:3, :3] @ m[:3, :2])
        ok = (pc[:, 2] > 1e-6) & (np.abs(np.linalg.det(jac)) > 1e-6)
        out = np.zeros((4, 2))
        if ok.any():
            out[ok] = np.linalg.solve(jac[ok], d_px[ok][:, :, None])[:, :, 0]
        return out

    # --- the moving layer ---------------------------------------------------------

    def draw_moving(self, cam: CameraState, *, full_frame: bool = False) -> MovingLayer:
        """Decals placed for ``cam``, then the moving bodies drawn as the world stands,
        plus the supersampled dot neighbourhoods when ``antialias`` > 1.

        The moving bodies are drawn only inside the image window their bounding boxes
        project to (:meth:`moving_window`): the TinyRenderer pays for every pixel of its
        image, drawn or not (about 19 ns), besides every shaded fragment (about 170 ns).
        ``full_frame`` draws the whole image instead, the reference the window is checked
        against (tests/drivers). (Leaving out the dot patches' pixels, which the patches
        replace, saved no time: each extra TinyRenderer call costs about 0.08 ms.)
        """
        self.sync_marker(cam)
        w, h = (int(v) for v in cam.config.resolution)
        patches = self.dot_patches(cam) if cam.config.antialias > 1 else []
        win = (0, 0, w, h) if full_frame else self.moving_window(cam)
        if win is None:
            empty = np.zeros((0, 0, 3), np.uint8)
            return MovingLayer(0, 0, empty, np.zeros((0, 0), np.float32), patches)
        x0, y0, x1, y1 = win
        bgr, depth = self._window_render(cam, x0, y0, x1, y1)
        return MovingLayer(x0, y0, bgr, depth, patches)

    def _window_render(
        self, cam: CameraState, x0: int, y0: int, x1: int, y1: int
    ) -> tuple[Image, npt.NDArray[np.float32]]:
        """The TinyRenderer's image of pixels [x0, x1) × [y0, y1) of the camera: an
        off-axis camera whose pixel (0, 0) is the full image's (x0, y0)."""
        pin, cid = cam.pinhole, self.bodies.cid
        if (x0, y0, x1, y1) == (0, 0, pin.width, pin.height):
            return tiny_render(cid, pin.width, pin.height, cam.view, cam.projection)
        sub = PinholeCamera(
            x1 - x0, y1 - y0, pin.focal_px, pin.cx - x0, pin.cy - y0, pin.pose, pin.near, pin.far
        )
        return tiny_render(cid, x1 - x0, y1 - y0, cam.view, sub.projection_matrix())

    def _moving_points(self) -> FloatArray:
        """N×3 world points (m) whose convex hull holds every visible moving body.

        The corners of each robot link's and object's bounding box (pybullet's, from its
        collision shape, which is the visual box here) and of the marker decals: the
        trapezoid's corners and a cube around each dot, however jittered.
        """
        w = self.bodies
        cid, rid = w.cid, w.robot.body
        boxes = [p.getAABB(rid, link, physicsClientId=cid) for link in w.robot.visual_links]
        boxes += [p.getAABB(o.body, -1, physicsClientId=cid) for o in w.objects.values()]
        lo = np.array([b[0] for b in boxes])
        hi = np.array([b[1] for b in boxes])
        corners = np.where(_BOX_CORNERS[None, :, :], hi[:, None, :], lo[:, None, :]).reshape(-1, 3)
        trap = w.body_pose(w.marker.trapezoid)
        decals = [w.marker.trapezoid_verts @ trap[:3, :3].T + trap[:3, 3]]
        r = w.marker.dot_radius + DOT_LIFT
        for body in w.marker.dots:
            c = np.asarray(p.getBasePositionAndOrientation(body, physicsClientId=cid)[0])
            decals.append(c + r * (2.0 * _BOX_CORNERS - 1.0))
        return np.vstack([corners, *decals])

    def moving_window(self, cam: CameraState) -> tuple[int, int, int, int] | None:
        """The image window (x0, y0, x1, y1), px, end-exclusive, outside which no moving
        body can appear; None when none is in view, the whole image when one reaches
        behind the camera's near plane (its projection is then no bound)."""
        pin = cam.pinhole
        pc = pin.to_camera(self._moving_points())
        if (pc[:, 2] <= pin.near).any():
            return 0, 0, pin.width, pin.height
        return _pixel_window(pin, pc)

    def dot_windows(self, cam: CameraState) -> list[tuple[int, int, int, int]]:
        """Each marker dot's image window (x0, y0, x1, y1), px, end-exclusive, as placed for
        ``cam``: the projection of a cube around the dot, 2 px wider each way. Empty when
        a dot reaches behind the near plane; a dot outside the image or too large to
        supersample (over 40000 px) gets no window."""
        pin, w = cam.pinhole, self.bodies
        r = w.marker.dot_radius + DOT_LIFT
        out = []
        for body in w.marker.dots:
            c = np.asarray(p.getBasePositionAndOrientation(body, physicsClientId=w.cid)[0])
            pc = pin.to_camera(c + r * (2.0 * _BOX_CORNERS - 1.0))
            if (pc[:, 2] <= pin.near).any():
                return []
            win = _pixel_window(pin, pc)
            if win is not None:
                x0, y0, x1, y1 = win
                if x1 - x0 >= 2 and y1 - y0 >= 2 and (x1 - x0) * (y1 - y0) <= 40000:
                    out.append(win)
        return out

    def dot_patches(self, cam: CameraState) -> list[tuple[int, int, Image]]:
        """Each marker dot's neighbourhood rendered at ``antialias``² samples per pixel.

        A real sensor integrates light over each pixel's area; the TinyRenderer samples
        pixel centres, so a dot of a few pixels would have a centroid that jumps as it
        crosses the pixel grid. The dot centres are the tracker's only sub-pixel
        measurement, so only each dot's window (:meth:`dot_windows`) is supersampled, then
        area-averaged down; what lies around a dot inside the trapezoid is flat blue,
        the same at any sampling. (The marker's whole square cost 3× more at 640×480: the
        TinyRenderer scans every triangle of the wrist behind the plate in it.)
        """
        return [
            (x0, y0, self._supersampled(cam, x0, y0, x1, y1))
            for x0, y0, x1, y1 in self.dot_windows(cam)
        ]

    def _supersampled(self, cam: CameraState, x0: int, y0: int, x1: int, y1: int) -> Image:
        """Pixels [x0, x1) × [y0, y1) drawn at ``antialias``² samples each, over the
        static layer by depth, then area-averaged to one sample per pixel."""
        s = int(cam.config.antialias)
        pin = cam.pinhole
        w, h = (x1 - x0) * s, (y1 - y0) * s
        # Sub-pixel j of the window covers full-image x0 − ½ + (j + ½)/s (pixel centres).
        sub = PinholeCamera(
            w,
            h,
            pin.focal_px * s,
            s * (pin.cx - x0 + 0.5) - 0.5,
            s * (pin.cy - y0 + 0.5) - 0.5,
            pin.pose,
            pin.near,
            pin.far,
        )
        moving, d = tiny_render(self.bodies.cid, w, h, cam.view, sub.projection_matrix())
        back = cv2.resize(cam.static_bgr[y0:y1, x0:x1], (w, h), interpolation=cv2.INTER_NEAREST)
        back_d = cv2.resize(cam.static_depth[y0:y1, x0:x1], (w, h), interpolation=cv2.INTER_NEAREST)
        cv2.copyTo(moving, (d < back_d).view(np.uint8), back)
        small = cv2.resize(back, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        return small.astype(np.uint8, copy=False)

    def render(self, name: str, out: Image | None = None) -> Image:
        """Camera ``name``'s image of the world as it stands (H×W×3 BGR uint8), into
        ``out`` when given; the cover is the caller's to apply."""
        cam = self.camera(name)
        return compose(cam, self.draw_moving(cam), out)

    # --- snapshots for the render workers -----------------------------------------

    def snapshot(self) -> bytes:
        """What a render worker needs of the world as it stands, as float64 bytes.

        The driven joints' positions (arm, then fingers; rad, m) and every object's base
        position (m) and xyzw quaternion, in scene order.
        """
        w = self.bodies
        states = p.getJointStates(w.robot.body, w.robot.driven, physicsClientId=w.cid)
        vals = [s[0] for s in states]
        for obj in w.objects.values():
            pos, orn = p.getBasePositionAndOrientation(obj.body, physicsClientId=w.cid)
            vals += [*pos, *orn]
        return np.array(vals, dtype=np.float64).tobytes()

    def show_snapshot(self, snapshot: FloatArray) -> None:
        """Pose this world's bodies as another world's :meth:`snapshot` describes.

        Raises ``ValueError`` when the snapshot does not fit this scene.
        """
        w = self.bodies
        driven = w.robot.driven
        n = len(driven)
        if snapshot.shape != (n + 7 * len(w.objects),):
            raise ValueError(
                f"snapshot: {snapshot.shape} values do not describe this scene's "
                f"{n} joints and {len(w.objects)} objects"
            )
        cid, rid = w.cid, w.robot.body
        for k, j in enumerate(driven):
            p.resetJointState(rid, j, float(snapshot[k]), 0.0, physicsClientId=cid)
        for i, obj in enumerate(w.objects.values()):
            v = snapshot[n + 7 * i : n + 7 * i + 7]
            p.resetBasePositionAndOrientation(
                obj.body, v[:3].tolist(), v[3:].tolist(), physicsClientId=cid
            )
        w.marker.state = "dirty"


def _pixel_window(pin: PinholeCamera, pc: FloatArray) -> tuple[int, int, int, int] | None:
    """The image window (x0, y0, x1, y1), px, end-exclusive, that holds the projections of
    the camera-frame points ``pc`` (N×3, m, all in front of the camera), 2 px wider each
    way (the renderer's pixel grid sits up to a pixel from OpenCV's) and clipped to the
    image; None when that leaves nothing."""
    uv = pin.focal_px * pc[:, :2] / pc[:, 2:] + np.array([pin.cx, pin.cy])
    x0 = max(int(np.floor(uv[:, 0].min())) - 2, 0)
    y0 = max(int(np.floor(uv[:, 1].min())) - 2, 0)
    x1 = min(int(np.ceil(uv[:, 0].max())) + 3, pin.width)
    y1 = min(int(np.ceil(uv[:, 1].max())) + 3, pin.height)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def compose(cam: CameraState, drawn: MovingLayer, out: Image | None = None) -> Image:
    """The final image: the moving bodies over the static layer where nearer, the
    supersampled dot patches, then the brightness.

    Writes into ``out`` (H×W×3 uint8) when given, else into a new array; returns it.
    """
    if out is None:
        out = cam.static_bgr.copy()
    else:
        np.copyto(out, cam.static_bgr)
    h, w = drawn.depth.shape
    if h and w:
        y0, x0 = drawn.y0, drawn.x0
        nearer = (drawn.depth < cam.static_depth[y0 : y0 + h, x0 : x0 + w]).view(np.uint8)
        cv2.copyTo(drawn.bgr, nearer, out[y0 : y0 + h, x0 : x0 + w])  # in place: a view
    for px, py, img in drawn.patches:
        out[py : py + img.shape[0], px : px + img.shape[1]] = img
    if cam.config.brightness != 1.0:
        cv2.convertScaleAbs(out, dst=out, alpha=cam.config.brightness)
    return out
