"""``cell bench recording``: what each recording codec costs in tracker accuracy (px).

A simulated session (the default cell's two cameras, noise-free, the arm moving a few
degrees about home) is recorded once with FFV1, which is lossless; its frames are then
encoded again with MJPG and mp4v. For every codec the tracker runs on the decoded frames
and its dots are compared with the simulator's exact dot positions from the sidecar. The
FFV1 row is the tracker's own error on these images; the others add their compression.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cell.config import parse_config
from cell.core.types import Frame
from cell.vision.marker import MarkerTracker
from drivers.camera.recording import Codec, Recording, RecordingWriter
from tools.cameras import record

CODECS: tuple[Codec, ...] = ("FFV1", "MJPG", "mp4v")


@dataclass(frozen=True)
class CodecError:
    """Tracker dots against the truth on one codec's decoded frames.

    Attributes:
        codec: the codec.
        frames: frames compared (truth in view).
        found: fraction of them in which the tracker found the marker.
        median_px, p95_px, max_px: dot position error, px (Euclidean, every dot).
        bytes_per_frame: mean encoded size of one frame, bytes.
    """

    codec: str
    frames: int
    found: float
    median_px: float
    p95_px: float
    max_px: float
    bytes_per_frame: float


def noise_free_config(seconds_hint: float = 0.0) -> dict[str, Any]:
    """The default cell with noise-free cameras (the raw config mapping)."""
    common = {"look_at": [0.9, 0.0, 0.8], "fov_deg": 30.0, "resolution": [640, 480]}
    return {
        "cameras": [
            {"name": "left", "position": [3.2, -0.96, 1.3], **common},
            {"name": "right", "position": [3.2, 0.96, 1.3], **common},
        ]
    }


def tracker_errors(recording: Recording) -> dict[str, np.ndarray | None]:
    """Per recorded frame (all cameras), the 4 dot errors (px), or None where not found."""
    out: dict[str, np.ndarray | None] = {}
    for name in recording.cameras:
        tracker = MarkerTracker()
        for rec, image in recording.frames(name):
            truth = rec.marker_px
            if truth is None or not (rec.truth or {}).get("in_view", False):
                continue
            det = tracker.detect(image)
            key = f"{name}/{rec.seq}"
            out[key] = None if det is None else np.linalg.norm(det.points - truth, axis=1)
    return out


def transcode(src: Recording, out: Path, codec: Codec) -> Recording:
    """Encode a recording's decoded frames again with ``codec`` (sidecars kept)."""
    writer = RecordingWriter(out, codec)
    for name, cam in src.cameras.items():
        writer.add_camera(name, cam.resolution, cam.rate_hz, simulated=cam.simulated)
        for rec, image in src.frames(name):
            frame = Frame(name, rec.seq, rec.t_capture, image, rec.t_exposure, rec.t_arrival)
            writer.write(frame, rec.truth)
    writer.close()
    return Recording(out)


def codec_errors(
    seconds: float = 4.0, wiggle_deg: float = 3.0, workdir: Path | None = None
) -> list[CodecError]:
    """Record a noise-free session losslessly, re-encode it per codec, measure each."""
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(workdir or tmp)
        record(
            parse_config(noise_free_config()),
            base / "FFV1",
            seconds=seconds,
            codec="FFV1",
            wiggle_deg=wiggle_deg,
        )
        lossless = Recording(base / "FFV1")
        rows = []
        for codec in CODECS:
            rec = lossless if codec == "FFV1" else transcode(lossless, base / codec, codec)
            errs = tracker_errors(rec)
            found = [e for e in errs.values() if e is not None]
            flat = np.concatenate(found) if found else np.array([np.nan])
            n = sum(c.frames for c in rec.cameras.values())
            size = sum(c.video.stat().st_size for c in rec.cameras.values())
            rows.append(
                CodecError(
                    codec,
                    len(errs),
                    len(found) / max(len(errs), 1),
                    float(np.median(flat)),
                    float(np.quantile(flat, 0.95)),
                    float(np.max(flat)),
                    size / max(n, 1),
                )
            )
        return rows


def bench_recording() -> dict[str, Any]:
    """Print, per codec, the tracker's dot error against the truth and the frame size."""
    rows = codec_errors()
    print("tracker dots vs simulator truth, default cell (640×480, noise-free), 4 s, 3° wiggle")
    print("codec  frames  found   median px   p95 px   max px   kB/frame")
    for r in rows:
        print(
            f"{r.codec:5s}  {r.frames:6d}  {r.found:5.1%}  {r.median_px:10.4f}  "
            f"{r.p95_px:7.4f}  {r.max_px:7.4f}  {r.bytes_per_frame / 1e3:9.1f}"
        )
    return {r.codec: r.__dict__ for r in rows}
