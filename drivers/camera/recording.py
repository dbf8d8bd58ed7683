"""A recording of a cell's cameras: one compressed video per camera and a sidecar per video.

::

    DIR/recording.json          what was recorded: cameras, codec, frame counts, rates
    DIR/<camera>.avi | .mp4     the images (MJPG or FFV1 in AVI, mp4v in MP4)
    DIR/<camera>.jsonl          one JSON line per video frame, in order: index, seq,
                                t_capture, t_arrival, t_exposure (s, the recorded cell's
                                clock), and for a simulated camera ``truth``: the marker's
                                exact dot positions in the image (px, tracker order),
                                whether the marker is in view, and the joints (rad)

The codecs are those the opencv-python-headless wheel encodes: MJPG (JPEG per frame,
lossy), FFV1 (lossless) and mp4v (MPEG-4 part 2, lossy, inter-frame). Not H.264: the
wheel has no encoder for it. ``cell bench recording`` measures what each costs in tracker
accuracy.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal

import cv2
import numpy as np

from cell.core.errors import ConfigError, DriverUnavailable
from cell.core.types import Frame, Image

__all__ = ["CODECS", "Codec", "FrameRecord", "Recording", "RecordingWriter"]

Codec = Literal["MJPG", "FFV1", "mp4v"]
#: codec -> the container's file extension.
CODECS: Final[dict[str, str]] = {"MJPG": ".avi", "FFV1": ".avi", "mp4v": ".mp4"}
MANIFEST: Final = "recording.json"
FORMAT_VERSION: Final = 1


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


@dataclass(frozen=True)
class FrameRecord:
    """One recorded frame's sidecar line.

    Attributes:
        index: the frame's position in the camera's video, from 0.
        seq: the camera's sequence number when it was recorded.
        t_capture: capture time (s, the recorded cell's clock).
        t_arrival: arrival at the host (s), where the camera gave one.
        t_exposure: exposure time (s), where the camera's backend gave one.
        truth: the simulator's truth at the frame (simulated cameras only): ``marker_px``
            (4×2 px), ``in_view`` (bool), ``joints`` (6, rad).
    """

    index: int
    seq: int
    t_capture: float
    t_arrival: float | None = None
    t_exposure: float | None = None
    truth: dict[str, Any] | None = None

    def to_json(self) -> str:
        """The sidecar line (no newline)."""
        out: dict[str, Any] = {
            "index": self.index,
            "seq": self.seq,
            "t_capture": self.t_capture,
            "t_arrival": self.t_arrival,
            "t_exposure": self.t_exposure,
        }
        if self.truth is not None:
            out["truth"] = self.truth
        return json.dumps(out, separators=(",", ":"))

    @classmethod
    def from_json(cls, line: str) -> FrameRecord:
        """Parse a sidecar line; raises ``ValueError`` or ``KeyError`` on a bad one."""
        d = json.loads(line)
        return cls(
            index=int(d["index"]),
            seq=int(d["seq"]),
            t_capture=float(d["t_capture"]),
            t_arrival=_num(d.get("t_arrival")),
            t_exposure=_num(d.get("t_exposure")),
            truth=d.get("truth"),
        )

    @property
    def marker_px(self) -> np.ndarray | None:
        """The truth's 4×2 marker dots (px), or None without truth."""
        if self.truth is None or self.truth.get("marker_px") is None:
            return None
        return np.asarray(self.truth["marker_px"], dtype=np.float64)


@dataclass
class _Track:
    name: str
    file: str
    resolution: tuple[int, int]
    rate_hz: float
    writer: cv2.VideoWriter
    sidecar: Any
    frames: int = 0
    simulated: bool = False


@dataclass
class RecordingWriter:
    """Writes a recording, camera by camera and frame by frame (not thread-safe per camera).

    Args:
        out: the recording's directory (created).
        codec: the video codec.
        quality: MJPG's JPEG quality, 1–100 (the other codecs ignore it).
    """

    out: Path
    codec: Codec = "MJPG"
    quality: int = 95
    _tracks: dict[str, _Track] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.codec not in CODECS:
            raise ConfigError(
                f"codec: {self.codec!r} is not one the wheel encodes; use {', '.join(CODECS)}",
                key="codec",
            )
        self.out = Path(self.out)
        self.out.mkdir(parents=True, exist_ok=True)

    def add_camera(
        self, name: str, resolution: tuple[int, int], rate_hz: float, *, simulated: bool = False
    ) -> None:
        """Open the video and sidecar of camera ``name`` ((width, height) px, rate Hz)."""
        file = f"{name}{CODECS[self.codec]}"
        w, h = int(resolution[0]), int(resolution[1])
        # MJPG through OpenCV's own encoder, the one that takes a JPEG quality (FFmpeg's
        # ignores it); the others through FFmpeg
        api = cv2.CAP_OPENCV_MJPEG if self.codec == "MJPG" else cv2.CAP_FFMPEG
        fourcc = cv2.VideoWriter.fourcc(*self.codec)
        writer = cv2.VideoWriter(str(self.out / file), api, fourcc, float(rate_hz), (w, h))
        if not writer.isOpened():
            raise DriverUnavailable(f"cannot write a {self.codec} video to {self.out / file}")
        if self.codec == "MJPG":
            writer.set(cv2.VIDEOWRITER_PROP_QUALITY, float(self.quality))
        sidecar = (self.out / f"{name}.jsonl").open("w", encoding="utf-8")
        self._tracks[name] = _Track(
            name, file, (w, h), float(rate_hz), writer, sidecar, simulated=simulated
        )

    def write(self, frame: Frame, truth: dict[str, Any] | None = None) -> None:
        """Append one frame of ``frame.camera`` and its sidecar line.

        Raises:
            ConfigError: the frame's size is not the camera's recorded resolution.
        """
        tr = self._tracks[frame.camera]
        h, w = frame.image.shape[:2]
        if (w, h) != tr.resolution:
            raise ConfigError(
                f"camera {frame.camera!r} delivered {w}×{h} px, not the "
                f"{tr.resolution[0]}×{tr.resolution[1]} px it is recorded at",
                camera=frame.camera,
            )
        tr.writer.write(np.ascontiguousarray(frame.image))
        rec = FrameRecord(
            tr.frames, frame.seq, frame.t_capture, frame.t_arrival, frame.t_exposure, truth
        )
        tr.sidecar.write(rec.to_json() + "\n")
        tr.frames += 1

    def close(self) -> Path:
        """Finish every video and write the manifest; returns its path."""
        cams = []
        for tr in self._tracks.values():
            tr.writer.release()
            tr.sidecar.close()
            cams.append(
                {
                    "name": tr.name,
                    "video": tr.file,
                    "sidecar": f"{tr.name}.jsonl",
                    "resolution": list(tr.resolution),
                    "rate_hz": tr.rate_hz,
                    "frames": tr.frames,
                    "simulated": tr.simulated,
                }
            )
        manifest = {"version": FORMAT_VERSION, "codec": self.codec, "cameras": cams}
        path = self.out / MANIFEST
        path.write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
        return path


@dataclass(frozen=True)
class RecordedCamera:
    """One camera of a recording, as its manifest entry describes it."""

    name: str
    video: Path
    sidecar: Path
    resolution: tuple[int, int]
    rate_hz: float
    frames: int
    simulated: bool


class Recording:
    """A recording on disk (read side). Raises ``ConfigError`` for a missing or bad one."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        manifest = self.path / MANIFEST
        try:
            data = json.loads(manifest.read_text(encoding="utf-8"))
            self.codec = str(data["codec"])
            self.cameras = {
                str(c["name"]): RecordedCamera(
                    name=str(c["name"]),
                    video=self.path / str(c["video"]),
                    sidecar=self.path / str(c["sidecar"]),
                    resolution=(int(c["resolution"][0]), int(c["resolution"][1])),
                    rate_hz=float(c["rate_hz"]),
                    frames=int(c["frames"]),
                    simulated=bool(c.get("simulated", False)),
                )
                for c in data["cameras"]
            }
        except OSError as exc:
            raise ConfigError(
                f"{self.path} is not a recording: cannot read its {MANIFEST} ({exc.strerror})",
                path=str(self.path),
            ) from None
        except (ValueError, KeyError, TypeError, IndexError) as exc:
            raise ConfigError(
                f"{manifest} is not a valid recording manifest ({exc})", path=str(self.path)
            ) from None

    def camera(self, name: str) -> RecordedCamera:
        """The recorded camera ``name``; raises ``ConfigError`` naming those there are."""
        if name not in self.cameras:
            raise ConfigError(
                f"recording {self.path} has no camera {name!r}; it has "
                f"{', '.join(self.cameras) or 'none'}",
                camera=name,
            )
        return self.cameras[name]

    def records(self, name: str) -> list[FrameRecord]:
        """Every sidecar line of camera ``name``, in video order."""
        cam = self.camera(name)
        try:
            lines = cam.sidecar.read_text(encoding="utf-8").splitlines()
            return [FrameRecord.from_json(line) for line in lines if line.strip()]
        except OSError as exc:
            raise ConfigError(f"cannot read {cam.sidecar}: {exc.strerror}") from None
        except (ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"{cam.sidecar} has a bad line ({exc})") from None

    def frames(self, name: str) -> Iterator[tuple[FrameRecord, Image]]:
        """Camera ``name``'s frames with their sidecar lines, decoded in order."""
        records = self.records(name)
        cap = cv2.VideoCapture(str(self.camera(name).video))
        if not cap.isOpened():
            raise DriverUnavailable(f"cannot open {self.camera(name).video}")
        try:
            for rec in records:
                ok, image = cap.read()
                if not ok or image is None:
                    return
                yield rec, np.asarray(image, dtype=np.uint8)
        finally:
            cap.release()
