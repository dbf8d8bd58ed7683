"""Live telemetry to the Rerun viewer (rerun-sdk 0.41) that never blocks the control loop.

Producers (the servo loop, the tracker stage, the event bus, calibration) only put small
records on a bounded queue; a background thread turns them into ``rerun`` calls. When the
queue is full a record is dropped and counted (``dropped``), never waited for. The thread
batches control ticks (``send_columns``, one call per entity per batch), JPEG-compresses
the decimated camera images and finds the dice in them, all off the control thread.

Sinks (several at once, :class:`TelemetrySettings`): a spawned viewer, a running viewer
by its gRPC URL, a gRPC server for remote viewers (loopback unless configured otherwise:
it carries camera images and has no token) and an .rrd file, rotated by size or time. A
sink that cannot be opened is reported once, in the log and in :attr:`Telemetry.problems`,
and the cell runs on without it.

Entity paths::

    world/<robot>/...               the arm from its URDF; world/robot/tf/<joint> per tick
    world/cameras/<name>            camera frusta at their poses (simulation only)
    world/dice/<name>               the dice (simulation only)
    cameras/<name>/image            the camera image, JPEG (decimated)
    cameras/<name>/image/detected   the detected marker dots
    cameras/<name>/image/reference  where the trajectory's reference puts them now
    cameras/<name>/image/target     the goal's dots
    cameras/<name>/image/dice       the dice found in the image (top faces)
    affine/<name>/<mode>            [measured, reference], per camera and affine mode
    joints/<joint>/command          joint set-point (deg); .../limits [lower, upper] (deg)
    joints/<joint>/position         joint reading (deg), on ticks that read the joints
    control/error_norm              tracking error (px)
    control/loop_period_ms          period of the control tick (ms)
    control/lateness_ms             how late the tick began after its deadline (ms)
    jacobian/singular_values        of the weighted Jacobian, at each calibration
    jacobian/condition_number       of the weighted Jacobian, at each calibration
    jacobian/diagnostics            the named diagnostics, as markdown text
    job/progress, job/step          the current step of a job: text and a step series
    events                          state changes, job progress and faults (with levels)

Timelines: ``tick`` (control tick number), ``capture_time`` (cell clock, s) and ``wall``
(Unix time).
"""

from __future__ import annotations

import logging
import math
import queue
import socket
import threading
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlparse

import numpy as np

from cell.core.lie import MODE_NAMES
from cell.core.types import FloatArray, Image, MarkerDetection

if TYPE_CHECKING:
    from cell.config import RerunConfig
    from cell.core.jacobian import JacobianDiagnostics

log = logging.getLogger(__name__)

#: The default joint names of a 6-axis arm (the URDF's revolute joints).
JOINT_NAMES: tuple[str, ...] = ("j1", "j2", "j3", "j4", "j5", "j6")

#: What an operator does next after each fault code (the text log's fault lines).
NEXT_STEP: dict[str, str] = {
    "MARKER_NOT_VISIBLE": "check that the marker is in every camera's view and lit, then "
    "jog it back into view and retry the move",
    "CAMERA_DROPPED": "the move goes on with the other cameras; check the lost camera's "
    "cable and view before the next job",
    "DIVERGED": "the Jacobian no longer fits the cell: recalibrate (POST /calibrate)",
    "OVERRUN": "the control loop misses its period: lower control.rate_hz or the load on "
    "the controller's computer",
    "MOVE_TIMEOUT": "the marker did not settle: check for an obstacle or a weak mode, "
    "recalibrate, or allow a longer move",
    "LIMIT_VIOLATION": "the set-point was beyond a joint limit: jog away from the limit "
    "or choose a goal inside the workspace",
    "HALTED": "find why the halt was raised, clear it (POST /reset), then retry",
    "JACOBIAN_ILL_CONDITIONED": "move the cameras apart or recalibrate with larger test movements",
    "NOT_CALIBRATED": "calibrate first (POST /calibrate)",
    "DRIVER_UNAVAILABLE": "check the robot or camera connection, then reset the cell",
    "GRASP_FAILED": "check the object's position and the gripper, then retry the pick",
    "TARGET_UNREACHABLE": "teach the goal by showing, or pick a goal all cameras agree on",
}
_DICE_EVERY = 5  # logged images per dice search
_TICK_BYTES = 600  # about what one control tick's columns add to a file
_DEFAULT_NEXT = "read the message, fix the cause, reset the cell (POST /reset) and retry"

_MODE_COLOURS = ((230, 90, 40), (40, 120, 230))  # measured, reference
_DICE_COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (230, 40, 40),
    "orange": (250, 150, 30),
    "yellow": (240, 220, 40),
    "green": (40, 200, 60),
    "cyan": (40, 210, 220),
    "blue": (50, 90, 240),
    "magenta": (220, 50, 200),
}


@dataclass(frozen=True)
class TelemetrySettings:
    """Where telemetry goes and what it keeps.

    Attributes:
        sinks: the sinks to open, any of ``spawn``, ``connect``, ``serve``, ``save``;
            empty: telemetry is off.
        save: .rrd file path for ``save``.
        url: viewer address for ``connect`` (``rerun+http://HOST:PORT/proxy``); None:
            Rerun's default local address.
        serve_port: gRPC port for ``serve`` (0: any free port).
        serve_host: interface the ``serve`` server binds (loopback by default).
        serve_memory: data the server keeps for late viewers (``512MiB``, ``10%``).
        rotate_mb: start a new .rrd file past this size (MB); None: never.
        rotate_s: start a new .rrd file after this long (s); None: never.
        image_every: log every n-th frame of each camera.
        jpeg_quality: JPEG quality (1..100) of the logged images.
        dice: find the dice (in every 5th logged image).
        queue_size: records held before new ones are dropped.
        batch_ticks: control ticks sent per ``send_columns`` batch.
    """

    sinks: tuple[str, ...] = ()
    save: str | None = None
    url: str | None = None
    serve_port: int = 9876
    serve_host: str = "127.0.0.1"
    serve_memory: str = "512MiB"
    rotate_mb: float | None = None
    rotate_s: float | None = None
    image_every: int = 10
    jpeg_quality: int = 75
    dice: bool = True
    queue_size: int = 4000
    batch_ticks: int = 10

    @classmethod
    def from_config(cls, cfg: RerunConfig) -> TelemetrySettings:
        """The settings of a ``telemetry.rerun`` config section."""
        serve = cfg.serve
        return cls(
            sinks=cfg.sinks,
            save=cfg.save,
            url=cfg.url,
            serve_port=9876 if serve is None else serve.port,
            serve_host="127.0.0.1" if serve is None else serve.host,
            serve_memory="512MiB" if serve is None else serve.memory_limit,
            rotate_mb=cfg.rotate_mb,
            rotate_s=cfg.rotate_s,
            image_every=cfg.image_every,
            jpeg_quality=cfg.jpeg_quality,
            dice=cfg.dice,
            queue_size=cfg.queue_size,
        )


@dataclass(frozen=True)
class TelemetryScene:
    """What the build layer knows of the cell's geometry, for the 3-D view.

    The controller never reads any of it; the telemetry thread only draws it.

    Attributes:
        urdf: the arm's URDF text, or None (no robot in 3-D).
        joint_names: the URDF joints the six joint values drive, base first.
        truth: the simulator's ground truth (keys ``cameras`` {name: {K, pose}} and
            ``dice`` {name: {pose, size_m, color}}, metres, world frame), or None where
            nothing is simulated. Called on the telemetry thread only.
        truth_period_s: how often the dice are redrawn from ``truth`` (wall s).
        image_sizes: camera name -> (width, height) px, for the frusta.
    """

    urdf: str | None = None
    joint_names: tuple[str, ...] = JOINT_NAMES
    truth: Callable[[], Mapping[str, Any]] | None = None
    truth_period_s: float = 0.5
    image_sizes: Mapping[str, tuple[int, int]] = field(default_factory=dict)


def next_step(code: str) -> str:
    """What an operator does after the fault ``code``."""
    return NEXT_STEP.get(code, _DEFAULT_NEXT)


def _rotated_path(base: Path, index: int) -> Path:
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S")
    return base.with_name(f"{base.stem}-{stamp}-{index:03d}{base.suffix or '.rrd'}")


def _probe(url: str | None, timeout_s: float = 0.3, wait_s: float = 0.0) -> str | None:
    """Why a viewer at ``url`` cannot be reached (None: something listens there), trying
    for up to ``wait_s`` (s) for one that is starting."""
    parsed = urlparse(url or "rerun+http://127.0.0.1:9876/proxy")
    host = parsed.hostname or "127.0.0.1"
    port = parsed.port or (443 if parsed.scheme.endswith("https") else 9876)
    until = time.monotonic() + wait_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=timeout_s):
                return None
        except OSError as exc:
            if time.monotonic() >= until:
                return exc.strerror or type(exc).__name__
        time.sleep(0.1)


def _rerun_executable() -> str | None:
    """The viewer beside this Python (a virtual environment's bin/), or None: on PATH."""
    import sys

    exe = Path(sys.executable).parent / "rerun"
    return str(exe) if exe.exists() else None


class _Ticks:
    """Control ticks gathered for one ``send_columns`` batch."""

    def __init__(self) -> None:
        self.tick: list[int] = []
        self.t: list[float] = []
        self.wall: list[float] = []
        self.err: list[float] = []
        self.period: list[float] = []
        self.late: list[float] = []
        self.q_cmd: list[FloatArray] = []
        self.q_meas: list[tuple[int, FloatArray]] = []  # (row, q) where read
        self.modes: dict[str, list[tuple[int, FloatArray, FloatArray]]] = {}

    def __len__(self) -> int:
        return len(self.tick)


class Telemetry:
    """A non-blocking Rerun sink; ``enabled`` is False when no sink is configured."""

    def __init__(
        self,
        settings: TelemetrySettings,
        scene: TelemetryScene | None = None,
        *,
        application_id: str = "cell_controller",
    ) -> None:
        self.settings = settings
        self.scene = scene or TelemetryScene()
        self.application_id = application_id
        self.enabled = bool(settings.sinks)
        self.dropped = 0
        self.logged = 0
        self.problems: list[str] = []  # each sink that could not open, said once
        self.files: list[Path] = []  # the .rrd files written, oldest first
        self.serve_uri: str | None = None
        self._queue: queue.Queue[tuple[str, tuple[Any, ...]] | None] = queue.Queue(
            settings.queue_size
        )
        self._frames: dict[str, int] = {}
        self._dice_frames: dict[str, int] = {}  # logged images per camera
        self._thread: threading.Thread | None = None
        self._live: Any = None  # the stream to the viewers (spawn, connect, serve)
        self._file: Any = None  # the stream to the current .rrd file
        self._file_opened = 0.0
        self._file_bytes = 0  # payload sent to the current file (bytes)
        self._recording_id = str(uuid.uuid4())
        self._cameras: list[str] = []
        self._limits_deg: tuple[FloatArray, FloatArray] | None = None
        self._urdf: Any = None
        self._last_truth = -math.inf
        self._step = 0

    # --- life ---------------------------------------------------------------------------

    def start(
        self,
        cameras: Sequence[str] = (),
        limits: tuple[FloatArray, FloatArray] | None = None,
    ) -> None:
        """Open the sinks, send the layout and the static scene, start the writer thread.

        ``cameras`` names the views of the layout; ``limits`` are the joints' (lower,
        upper) in rad. Nothing happens when telemetry is off; a sink that cannot open is
        reported once and left out.
        """
        if not self.enabled or self._thread is not None:
            return
        self._cameras = list(cameras)
        if limits is not None:
            self._limits_deg = (np.degrees(limits[0]), np.degrees(limits[1]))
        self._load_urdf()
        self._open_live()
        if "save" in self.settings.sinks:
            self._open_file()
        if self._live is None and self._file is None:
            self.enabled = False  # every sink failed: run as if off
            return
        self._thread = threading.Thread(target=self._run, name="telemetry", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Write what is queued, then close the sinks."""
        if self._thread is None:
            return
        self._queue.put(None)
        self._thread.join(timeout=10.0)
        self._thread = None
        for rec in self._streams():
            try:
                rec.flush()
                rec.disconnect()
            except Exception:  # a viewer that went away must not fail the shutdown
                log.warning("telemetry sink did not close cleanly", exc_info=True)
        self._live = self._file = None

    def _problem(self, text: str) -> None:
        self.problems.append(text)
        log.warning("telemetry: %s; the cell runs on without it", text)

    def _streams(self) -> list[Any]:
        return [r for r in (self._live, self._file) if r is not None]

    def _load_urdf(self) -> None:
        if self.scene.urdf is None:
            return
        import tempfile

        import rerun as rr

        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "robot.urdf"
            path.write_text(self.scene.urdf, encoding="utf-8")
            self._urdf = rr.urdf.UrdfTree.from_file_path(
                # the prefix is one path part: the model lands at world/<robot name>
                path,
                "world",
                static_transform_entity_path="world/robot/tf_static",
            )

    def _new_stream(self) -> Any:
        import rerun as rr

        return rr.RecordingStream(self.application_id, recording_id=self._recording_id)

    def _open_live(self) -> None:
        import rerun as rr

        s = self.settings
        sinks: list[Any] = []
        rec = self._new_stream()
        if "spawn" in s.sinks:
            port = _free_port()
            url = f"rerun+http://127.0.0.1:{port}/proxy"
            try:
                rr.spawn(
                    port=port,
                    connect=False,
                    hide_welcome_screen=True,
                    executable_path=_rerun_executable(),
                    recording=rec,
                )
                why = _probe(url, timeout_s=0.5, wait_s=5.0)
            except Exception as exc:
                why = str(exc)
            if why is None:
                sinks.append(rr.GrpcSink(url))
            else:
                self._problem(
                    f"cannot spawn a Rerun viewer ({why}): it needs a display; use "
                    "telemetry.rerun.serve and open it from another desk instead"
                )
        if "connect" in s.sinks:
            why = _probe(s.url)
            if why is None:
                sinks.append(rr.GrpcSink(s.url))
            else:
                self._problem(
                    f"no Rerun viewer at {s.url or 'the default address'} ({why}); start "
                    "one with `rerun` or fix telemetry.rerun.connect"
                )
        server: Any = None
        if "serve" in s.sinks:
            try:
                server = rr.GrpcServerSink(
                    s.serve_host, s.serve_port, server_memory_limit=s.serve_memory
                )
                sinks.append(server)
            except Exception as exc:
                self._problem(
                    f"cannot serve gRPC on {s.serve_host}:{s.serve_port} ({exc}); pick "
                    "another telemetry.rerun.serve.port"
                )
                server = None
        if not sinks:
            return
        try:
            rec.set_sinks(*sinks, default_blueprint=self.blueprint())
        except Exception as exc:
            self._problem(f"cannot open the viewer sinks ({exc})")
            return
        if server is not None:
            self.serve_uri = str(server.uri)
            log.info("telemetry: Rerun viewers connect to %s", self.serve_uri)
        self._live = rec
        self._prime(rec)

    def _open_file(self) -> None:
        s = self.settings
        assert s.save is not None
        base = Path(s.save)
        rotating = s.rotate_mb is not None or s.rotate_s is not None
        path = _rotated_path(base, len(self.files)) if rotating else base
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            rec = self._new_stream()
            rec.save(path, default_blueprint=self.blueprint())
        except Exception as exc:
            self._problem(f"cannot write {path} ({exc}); fix telemetry.rerun.save")
            return
        old, self._file = self._file, rec
        self._file_opened = time.monotonic()
        self._file_bytes = 0
        self.files.append(path)
        self._prime(rec)
        if old is not None:
            old.flush()
            old.disconnect()

    def _rotate_if_due(self) -> None:
        s = self.settings
        if self._file is None or not (s.rotate_mb or s.rotate_s):
            return
        due = s.rotate_s is not None and time.monotonic() - self._file_opened >= s.rotate_s
        if not due and s.rotate_mb is not None:
            # what was sent counts too: the file on disk lags by the batcher's flush
            try:
                size = max(self.files[-1].stat().st_size, self._file_bytes)
            except OSError:
                size = self._file_bytes
            due = size >= s.rotate_mb * 1e6
        if due:
            self._open_file()

    # --- the layout and the static scene ------------------------------------------------

    def blueprint(self) -> Any:
        """The default layout: 3-D view and log, one view per camera, series in tabs."""
        import rerun.blueprint as rrb

        cams = self._cameras
        camera_views = [rrb.Spatial2DView(origin=f"/cameras/{c}", name=c) for c in cams]
        mode_tabs = [
            rrb.Grid(
                *[
                    rrb.TimeSeriesView(origin=f"/affine/{c}/{m}", name=f"{c}: {m}")
                    for m in MODE_NAMES
                ],
                grid_columns=2,
                name=f"modes {c}",
            )
            for c in cams
        ]
        joints = rrb.Grid(
            *[
                rrb.TimeSeriesView(origin=f"/joints/{j}", name=f"{j} (deg)")
                for j in self.scene.joint_names
            ],
            grid_columns=2,
            name="joints",
        )
        control = rrb.Vertical(
            rrb.TimeSeriesView(origin="/control/error_norm", name="error norm (px)"),
            rrb.TimeSeriesView(
                origin="/control",
                contents=["/control/loop_period_ms", "/control/lateness_ms"],
                name="loop period and lateness (ms)",
            ),
            rrb.TimeSeriesView(origin="/job/step", name="job step"),
            name="control",
        )
        jac = rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/jacobian/singular_values", name="singular values"),
                rrb.TimeSeriesView(origin="/jacobian/condition_number", name="condition number"),
            ),
            rrb.TextDocumentView(origin="/jacobian/diagnostics", name="diagnostics"),
            name="Jacobian",
        )
        left = rrb.Vertical(
            rrb.Spatial3DView(
                origin="/world",
                # the URDF's collision boxes would hide its visual ones
                contents=["+ /world/**", "- /world/*/collision_geometries/**"],
                name="cell (3-D)",
                # from the side, above the table: the arm, the dice and both cameras
                eye_controls=rrb.EyeControls3D(
                    position=[2.3, -3.0, 1.9], look_target=[1.4, 0.1, 0.7], eye_up=[0, 0, 1]
                ),
            ),
            rrb.TextLogView(origin="/", contents=["/events", "/job/progress"], name="log"),
            row_shares=[3, 1],
        )
        middle = rrb.Vertical(*camera_views) if camera_views else None
        right = rrb.Tabs(*mode_tabs, joints, control, jac)
        parts = [p for p in (left, middle, right) if p is not None]
        return rrb.Blueprint(
            rrb.Horizontal(*parts, column_shares=[3, 2, 4][-len(parts) :]),
            rrb.TimePanel(timeline="capture_time", play_state="following"),
            collapse_panels=True,
        )

    def _prime(self, rec: Any) -> None:
        """Static content a new stream (viewer or file) starts with."""
        import rerun as rr

        for c in self._cameras:
            for m in MODE_NAMES:
                rec.log(
                    f"affine/{c}/{m}",
                    rr.SeriesLines(
                        names=[f"{m} measured", f"{m} reference"],
                        colors=list(_MODE_COLOURS),
                        widths=[1.5, 1.0],
                    ),
                    static=True,
                )
        for j in self.scene.joint_names:
            rec.log(
                f"joints/{j}/command",
                rr.SeriesLines(names=[f"{j} command"], colors=[(230, 90, 40)]),
                static=True,
            )
            rec.log(
                f"joints/{j}/position",
                rr.SeriesPoints(names=[f"{j} position"], colors=[(40, 120, 230)]),
                static=True,
            )
            rec.log(
                f"joints/{j}/limits",
                rr.SeriesLines(
                    names=[f"{j} lower limit", f"{j} upper limit"],
                    colors=[(150, 150, 150), (150, 150, 150)],
                ),
                static=True,
            )
        for path, name in (
            ("control/error_norm", "error norm (px)"),
            ("control/loop_period_ms", "loop period (ms)"),
            ("control/lateness_ms", "lateness (ms)"),
            ("jacobian/condition_number", "condition number"),
            ("job/step", "job step"),
        ):
            rec.log(path, rr.SeriesLines(names=[name]), static=True)
        rec.log(
            "jacobian/singular_values",
            rr.SeriesPoints(names=[f"σ{i + 1}" for i in range(6)], marker_sizes=[3.0] * 6),
            static=True,
        )
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if self._urdf is not None:
            self._urdf.log_urdf_to_recording(rec)
            root = self._urdf.root_link().name
            rec.log(
                "world/robot/base",
                rr.Transform3D(parent_frame="tf#/world", child_frame=root),
                static=True,
            )
        self._log_truth([rec], cameras=True)

    def _log_truth(self, recs: list[Any], *, cameras: bool) -> None:
        """Camera frusta (``cameras``) and the dice, from the simulator's ground truth."""
        if self.scene.truth is None:
            return
        import rerun as rr

        try:
            truth = self.scene.truth()
        except Exception:  # a world closed under us: nothing more to draw
            return
        if cameras:
            for name, cam in truth.get("cameras", {}).items():
                pose = np.asarray(cam["pose"], dtype=float)
                k = np.asarray(cam["K"], dtype=float)
                size = self.scene.image_sizes.get(name) or (
                    round(2 * float(k[0, 2])),
                    round(2 * float(k[1, 2])),
                )
                for rec in recs:
                    rec.log(
                        f"world/cameras/{name}",
                        rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]),
                        rr.Pinhole(
                            image_from_camera=k,
                            resolution=list(size),
                            camera_xyz=rr.ViewCoordinates.RDF,
                            image_plane_distance=0.4,
                        ),
                        static=True,
                    )
        for name, die in truth.get("dice", {}).items():
            pose = np.asarray(die["pose"], dtype=float)
            half = float(die["size_m"]) / 2
            colour = die.get("color")
            rgb = _DICE_COLOURS.get(colour, (200, 200, 200)) if isinstance(colour, str) else None
            for rec in recs:
                rec.log(
                    f"world/dice/{name}",
                    rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]),
                    rr.Boxes3D(
                        half_sizes=[[half, half, half]],
                        colors=None if rgb is None else [rgb],
                        labels=[name],
                        fill_mode="solid",
                    ),
                )

    # --- producers: cheap, never block ------------------------------------------------------

    def _put(self, kind: str, *args: Any) -> None:
        if not self.enabled:
            return
        try:
            self._queue.put_nowait((kind, args))
        except queue.Full:
            self.dropped += 1

    def tick(
        self,
        tick: int,
        t: float,
        cameras: list[str],
        measured: FloatArray,
        reference: FloatArray,
        q: FloatArray,
        error_norm: float,
        period_ms: float | None,
        lateness_ms: float = 0.0,
        q_measured: FloatArray | None = None,
    ) -> None:
        """One control tick: affine poses (6k), commanded joints (rad), error (px),
        period and lateness (ms), and the joint reading (rad) on ticks that read it."""
        if not self.enabled:
            return
        self._put(
            "tick",
            tick,
            t,
            time.time(),
            tuple(cameras),
            measured.copy(),
            reference.copy(),
            q.copy(),
            error_norm,
            period_ms,
            lateness_ms,
            None if q_measured is None else q_measured.copy(),
        )

    def frame(
        self,
        camera: str,
        seq: int,
        t: float,
        image: Image,
        points: FloatArray | None,
        target: FloatArray | None = None,
        reference: FloatArray | None = None,
    ) -> None:
        """One camera frame (BGR) with its detected, target and reference dots (4×2 px);
        only every ``image_every``-th of each camera is kept."""
        if not self.enabled:
            return
        n = self._frames.get(camera, 0)
        self._frames[camera] = n + 1
        if n % self.settings.image_every:
            return
        self._put(
            "frame",
            camera,
            seq,
            t,
            time.time(),
            image,
            None if points is None else np.asarray(points, dtype=float).copy(),
            None if target is None else np.asarray(target, dtype=float).copy(),
            None if reference is None else np.asarray(reference, dtype=float).copy(),
        )

    def singular_values(self, values: FloatArray) -> None:
        """The weighted Jacobian's singular values, at calibration."""
        self._put("sv", np.asarray(values, dtype=float).copy(), None)

    def calibration(self, diagnostics: JacobianDiagnostics) -> None:
        """A calibration's singular values, condition number and named diagnostics."""
        d = diagnostics
        lines = [
            "## Jacobian at calibration",
            "",
            f"- condition number: **{d.condition_number:.3g}**, rank {d.rank}",
            "- singular values: " + ", ".join(f"{v:.4g}" for v in d.singular_values),
            "- joint SNR: " + ", ".join(f"{v:.3g}" for v in d.joint_snr),
            "- joint resolution (mdeg): "
            + ", ".join(f"{math.degrees(v) * 1e3:.3g}" for v in d.joint_resolution_rad),
        ]
        for (i, j), angle in d.stereo_angle_deg.items():
            lines.append(f"- stereo angle cameras {i}-{j}: {angle:.1f}°")
        lines += ["", "### Findings", ""]
        lines += [f"- **{w.code}**: {w.message}" for w in d.warnings] or ["- none"]
        self._put(
            "sv",
            np.asarray(d.singular_values, dtype=float).copy(),
            (float(d.condition_number), "\n".join(lines)),
        )

    def joints(self, t: float, q: FloatArray) -> None:
        """A joint reading (rad) at cell time ``t`` (s) outside the servo loop (after a
        jog or a calibration movement): the robot in 3-D and the joint positions."""
        self._put("joints", t, time.time(), np.asarray(q, dtype=float).copy())

    def event(self, text: str, level: str = "INFO") -> None:
        """A state change, job progress or fault, as a text log line."""
        self._put("event", text, level, time.time())

    def job_step(self, job_id: str, step: int, of: int, kind: str) -> None:
        """A job's current step (1-based ``step`` of ``of``), as text and a step marker."""
        self._put("step", job_id, step, of, kind, time.time())

    # --- the writer thread ------------------------------------------------------------------

    def _run(self) -> None:
        batch = _Ticks()
        while True:
            try:
                item = self._queue.get(timeout=0.1)
            except queue.Empty:
                item = ("idle", ())
            if item is None:
                self._guard("tick", self._send_ticks, batch)
                return
            kind, args = item
            if kind == "tick":
                self._gather(batch, args)
                if len(batch) >= self.settings.batch_ticks:
                    self._guard("tick", self._send_ticks, batch)
                    batch = _Ticks()
                continue
            if len(batch):
                self._guard("tick", self._send_ticks, batch)
                batch = _Ticks()
            if kind == "frame":
                self._guard(kind, self._send_frame, *args)
            elif kind == "sv":
                self._guard(kind, self._send_calibration, *args)
            elif kind == "event":
                self._guard(kind, self._send_event, *args)
            elif kind == "step":
                self._guard(kind, self._send_step, *args)
            elif kind == "joints":
                self._guard(kind, self._send_joints, *args)
            now = time.monotonic()
            if self.scene.truth is not None and now - self._last_truth >= self.scene.truth_period_s:
                self._last_truth = now
                self._guard("truth", self._log_truth, self._streams(), cameras=False)
            self._guard("rotate", self._rotate_if_due)

    def _guard(self, kind: str, fn: Callable[..., None], *args: Any, **kw: Any) -> None:
        try:
            fn(*args, **kw)
        except Exception:  # a telemetry bug must never reach the control loop
            self.dropped += 1
            log.warning("telemetry record %s failed", kind, exc_info=True)

    def _log(self, path: str, *archetypes: Any, static: bool = False) -> None:
        for rec in self._streams():
            rec.log(path, *archetypes, static=static)

    def _set_times(self, *, tick: int | None = None, t: float | None, wall: float) -> None:
        for rec in self._streams():
            rec.set_time("wall", timestamp=wall)
            if tick is not None:
                rec.set_time("tick", sequence=tick)
            if t is not None:
                rec.set_time("capture_time", duration=t)

    @staticmethod
    def _gather(b: _Ticks, args: tuple[Any, ...]) -> None:
        tick, t, wall, cams, measured, reference, q, err, period, late, q_meas = args
        row = len(b.tick)
        b.tick.append(tick)
        b.t.append(t)
        b.wall.append(wall)
        b.err.append(err)
        b.period.append(math.nan if period is None else period)
        b.late.append(late)
        b.q_cmd.append(q)
        if q_meas is not None:
            b.q_meas.append((row, q_meas))
        for c, name in enumerate(cams):
            b.modes.setdefault(name, []).append(
                (row, measured[6 * c : 6 * c + 6], reference[6 * c : 6 * c + 6])
            )

    def _send_ticks(self, b: _Ticks) -> None:
        if not len(b):
            return
        import rerun as rr

        ticks = np.asarray(b.tick, dtype=np.int64)
        t = np.asarray(b.t, dtype=float)
        wall = np.asarray(b.wall, dtype=float)

        def index(rows: Any = slice(None)) -> list[Any]:
            return [
                rr.TimeColumn("tick", sequence=ticks[rows]),
                rr.TimeColumn("capture_time", duration=t[rows]),
                rr.TimeColumn("wall", timestamp=wall[rows]),
            ]

        sends: list[tuple[str, list[Any], Any]] = []
        for name, rows in b.modes.items():
            at = np.asarray([r for r, _, _ in rows])
            meas = np.stack([m for _, m, _ in rows])
            ref = np.stack([r for _, _, r in rows])
            for i, mode in enumerate(MODE_NAMES):
                vals = np.column_stack([meas[:, i], ref[:, i]])
                sends.append((f"affine/{name}/{mode}", index(at), rr.Scalars.columns(scalars=vals)))
        q_deg = np.degrees(np.stack(b.q_cmd))
        names = self.scene.joint_names
        for j, jn in enumerate(names[: q_deg.shape[1]]):
            sends.append((f"joints/{jn}/command", index(), rr.Scalars.columns(scalars=q_deg[:, j])))
            if self._limits_deg is not None:
                lo, hi = self._limits_deg
                lims = np.tile([lo[j], hi[j]], (len(b), 1))
                sends.append((f"joints/{jn}/limits", index(), rr.Scalars.columns(scalars=lims)))
        if b.q_meas:
            at = np.asarray([r for r, _ in b.q_meas])
            qm = np.degrees(np.stack([q for _, q in b.q_meas]))
            for j, jn in enumerate(names[: qm.shape[1]]):
                sends.append(
                    (f"joints/{jn}/position", index(at), rr.Scalars.columns(scalars=qm[:, j]))
                )
        period = np.asarray(b.period)
        ok = np.flatnonzero(np.isfinite(period))
        sends.append(("control/error_norm", index(), rr.Scalars.columns(scalars=np.asarray(b.err))))
        sends.append(
            ("control/lateness_ms", index(), rr.Scalars.columns(scalars=np.asarray(b.late)))
        )
        if len(ok):
            sends.append(
                ("control/loop_period_ms", index(ok), rr.Scalars.columns(scalars=period[ok]))
            )
        if self._urdf is not None:
            q_rad = np.radians(q_deg)
            for j, jn in enumerate(names[: q_rad.shape[1]]):
                joint = self._urdf.get_joint_by_name(jn)
                if joint is not None:
                    cols = joint.compute_transform_columns(q_rad[:, j].tolist(), clamp=False)
                    sends.append((f"world/robot/tf/{jn}", index(), cols))
        for rec in self._streams():
            for path, idx, cols in sends:
                rec.send_columns(path, indexes=idx, columns=cols)
                time.sleep(0)  # hand the GIL to the control loop between sends
        self.logged += len(b)
        self._file_bytes += _TICK_BYTES * len(b)

    def _send_frame(
        self,
        camera: str,
        _seq: int,
        t: float,
        wall: float,
        image: Image,
        points: FloatArray | None,
        target: FloatArray | None,
        reference: FloatArray | None,
    ) -> None:
        import cv2
        import rerun as rr

        self._set_times(t=t, wall=wall)
        base = f"cameras/{camera}/image"
        ok, jpeg = cv2.imencode(
            ".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.settings.jpeg_quality]
        )
        time.sleep(0)
        if ok:
            self._log(base, rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
            self._file_bytes += int(jpeg.size)
        self._log(f"{base}/detected", _dots(points, (255, 230, 0), "detected"))
        self._log(f"{base}/reference", _dots(reference, (60, 160, 255), "reference"))
        self._log(f"{base}/target", _dots(target, (40, 230, 80), "target"))
        n = self._dice_frames.get(camera, 0)
        self._dice_frames[camera] = n + 1
        # the dice rarely move: look for them in every 5th logged image only
        if self.settings.dice and n % _DICE_EVERY == 0:
            from cell.vision.dice import find_dice

            time.sleep(0)
            # the marker's blue plate is no die: skip the blob holding its dots
            marker = [] if points is None else [MarkerDetection(points, np.zeros(4), 0.0)]
            found = find_dice(image, exclude=marker)
            strips = [np.vstack([d.corners, d.corners[:1]]) for d in found]
            self._log(
                f"{base}/dice",
                rr.LineStrips2D(
                    strips,
                    colors=[_DICE_COLOURS.get(d.color, (255, 255, 255)) for d in found],
                    labels=[d.color for d in found],
                    radii=1.5,
                ),
            )
        self.logged += 1

    def _send_joints(self, t: float, wall: float, q: FloatArray) -> None:
        import rerun as rr

        self._set_times(t=t, wall=wall)
        for jn, value in zip(self.scene.joint_names, q, strict=False):
            self._log(f"joints/{jn}/position", rr.Scalars(math.degrees(float(value))))
            joint = None if self._urdf is None else self._urdf.get_joint_by_name(jn)
            if joint is not None:
                self._log(
                    f"world/robot/tf/{jn}", joint.compute_transform(float(value), clamp=False)
                )
        self.logged += 1

    def _send_calibration(self, values: FloatArray, extra: tuple[float, str] | None) -> None:
        import rerun as rr

        self._set_times(t=None, wall=time.time())
        self._log("jacobian/singular_values", rr.Scalars(values))
        if extra is not None:
            cond, text = extra
            if math.isfinite(cond):
                self._log("jacobian/condition_number", rr.Scalars(cond))
            self._log("jacobian/diagnostics", rr.TextDocument(text, media_type="text/markdown"))
        self.logged += 1

    def _send_event(self, text: str, level: str, wall: float) -> None:
        import rerun as rr

        self._set_times(t=None, wall=wall)
        self._log("events", rr.TextLog(text, level=level))
        self.logged += 1

    def _send_step(self, job_id: str, step: int, of: int, kind: str, wall: float) -> None:
        import rerun as rr

        self._set_times(t=None, wall=wall)
        self._log(
            "job/progress", rr.TextLog(f"job {job_id}: step {step} of {of}: {kind}", level="INFO")
        )
        self._log("job/step", rr.Scalars(float(step)))
        self.logged += 1


def _dots(points: FloatArray | None, colour: tuple[int, int, int], label: str) -> Any:
    import rerun as rr

    if points is None or not len(points):
        return rr.Points2D.cleared()
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    return rr.Points2D(
        pts, radii=5.0, colors=[colour], labels=[label] * len(pts), show_labels=False
    )


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
