"""Live telemetry to the Rerun viewer that never blocks the control loop.

Producers (the servo loop, the tracker stage, the event bus) only put small records on a
bounded queue; a background thread turns them into ``rerun`` log calls. When the queue is
full a record is dropped and counted (``dropped``), never waited for. Camera images are
decimated (every ``image_every``-th frame per camera).

Entity paths::

    cameras/<name>/image            the camera image (decimated)
    cameras/<name>/image/points     the detected dots
    cameras/<name>/image/target     the target dots of the current move
    affine/<name>/<mode>/measured   affine pose, per camera and mode
    affine/<name>/<mode>/reference  the trajectory's reference
    joints/q                        joint positions (deg)
    control/error_norm              tracking error (px)
    control/loop_period_ms          period of the control tick (ms)
    jacobian/singular_values        of the weighted Jacobian at calibration
    events                          state changes, job progress and faults

Timelines: ``tick`` (control tick number), ``capture_time`` (cell clock, s) and ``wall``
(Unix time).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from cell.core.lie import MODE_NAMES
from cell.core.types import FloatArray, Image

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TelemetrySettings:
    """Where telemetry goes.

    Attributes:
        mode: ``off``, ``save`` (to ``save``, an .rrd path), ``spawn`` (start a local
            viewer) or ``connect`` (to the viewer at ``url``, a ``rerun+http://`` address).
        save: .rrd file path for ``save``.
        url: viewer address for ``connect``; None means Rerun's default local address.
        image_every: log every n-th frame of each camera.
        queue_size: records held before new ones are dropped.
    """

    mode: str = "off"
    save: str | None = None
    url: str | None = None
    image_every: int = 10
    queue_size: int = 2000


class Telemetry:
    """A non-blocking Rerun sink; ``enabled`` is False when the mode is ``off``."""

    def __init__(self, settings: TelemetrySettings) -> None:
        self.settings = settings
        self.enabled = settings.mode != "off"
        self.dropped = 0
        self.logged = 0
        self._queue: queue.Queue[tuple[str, tuple[Any, ...]] | None] = queue.Queue(
            settings.queue_size
        )
        self._frames: dict[str, int] = {}
        self._thread: threading.Thread | None = None
        self._rec: Any = None

    def start(self) -> None:
        """Open the sink and start the writer thread (nothing happens when ``off``)."""
        if not self.enabled:
            return
        import rerun as rr

        rec = rr.RecordingStream("cell_controller")
        s = self.settings
        if s.mode == "save":
            if not s.save:
                raise ValueError("telemetry.rerun.save must name an .rrd file for mode 'save'")
            from pathlib import Path

            Path(s.save).parent.mkdir(parents=True, exist_ok=True)
            rec.save(s.save)
        elif s.mode == "spawn":
            rec.spawn()
        elif s.mode == "connect":
            rec.connect_grpc(s.url)
        else:
            raise ValueError(f"unknown telemetry mode {s.mode!r}")
        self._rec = rec
        self._thread = threading.Thread(target=self._run, name="telemetry", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Write what is queued, then close the sink."""
        if self._thread is None:
            return
        self._queue.put(None)
        self._thread.join(timeout=10.0)
        self._thread = None
        try:
            self._rec.flush()
            self._rec.disconnect()
        except Exception:  # a viewer that went away must not fail the shutdown
            log.warning("telemetry sink did not close cleanly", exc_info=True)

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
    ) -> None:
        """One control tick: affine poses (6k), joints (rad), error (px), period (ms)."""
        self._put(
            "tick",
            tick,
            t,
            list(cameras),
            measured.copy(),
            reference.copy(),
            q.copy(),
            error_norm,
            period_ms,
        )

    def frame(
        self,
        camera: str,
        seq: int,
        t: float,
        image: Image,
        points: FloatArray | None,
        target: FloatArray | None = None,
    ) -> None:
        """One camera frame; only every ``image_every``-th of each camera is kept."""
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
            image,
            None if points is None else points.copy(),
            None if target is None else np.asarray(target).copy(),
        )

    def singular_values(self, values: FloatArray) -> None:
        """The weighted Jacobian's singular values, at calibration."""
        self._put("sv", np.asarray(values, dtype=float).copy())

    def event(self, text: str, level: str = "INFO") -> None:
        """A state change, job progress or fault, as a text log line."""
        self._put("event", text, level)

    # --- the writer thread ------------------------------------------------------------------

    def _run(self) -> None:
        import rerun as rr

        rec = self._rec
        while True:
            item = self._queue.get()
            if item is None:
                return
            kind, args = item
            try:
                rec.set_time("wall", timestamp=time.time())
                if kind == "tick":
                    tick, t, cams, measured, reference, q, err, period = args
                    rec.set_time("tick", sequence=tick)
                    rec.set_time("capture_time", duration=t)
                    for c, name in enumerate(cams):
                        for m, mode in enumerate(MODE_NAMES):
                            i = 6 * c + m
                            rec.log(f"affine/{name}/{mode}/measured", rr.Scalars(measured[i]))
                            rec.log(f"affine/{name}/{mode}/reference", rr.Scalars(reference[i]))
                    rec.log("joints/q", rr.Scalars(np.degrees(q)))
                    rec.log("control/error_norm", rr.Scalars(err))
                    if period is not None:
                        rec.log("control/loop_period_ms", rr.Scalars(period))
                elif kind == "frame":
                    camera, _seq, t, image, points, target = args
                    rec.set_time("capture_time", duration=t)
                    base = f"cameras/{camera}/image"
                    rec.log(base, rr.Image(image, color_model="BGR"))
                    if points is not None:
                        rec.log(
                            f"{base}/points", rr.Points2D(points, radii=2.0, colors=[255, 255, 0])
                        )
                    if target is not None:
                        rec.log(
                            f"{base}/target", rr.Points2D(target, radii=2.0, colors=[0, 255, 0])
                        )
                elif kind == "sv":
                    rec.log("jacobian/singular_values", rr.Scalars(args[0]))
                elif kind == "event":
                    rec.log("events", rr.TextLog(args[0], level=args[1]))
                self.logged += 1
            except Exception:  # a telemetry bug must never reach the control loop
                self.dropped += 1
                log.warning("telemetry record %s failed", kind, exc_info=True)
