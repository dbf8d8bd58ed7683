"""The config keys of the real and the replayed camera: ``source: opencv`` and ``source: replay``.

Pure pydantic, like every driver's config model (:mod:`cell.config` imports it to load a
file): importing this module imports no OpenCV; the camera opens its device only when it
is built (:mod:`drivers.camera.opencv`, :mod:`drivers.camera.replay`).

Units: pixels, hertz, milliseconds (exposure), seconds (timeouts and backoff).
"""

from __future__ import annotations

from typing import Annotated, Final, Literal

from pydantic import Field, field_validator, model_validator

from cell.core.schema import Section

#: The one sentence for a GigE Vision camera (``backend: gige`` or a ``gige://`` device).
GIGE_UNSUPPORTED: Final = (
    "GigE Vision cameras need the vendor's SDK or Aravis, which the opencv-python-headless "
    "wheel does not carry; use a USB (V4L2) camera, a network stream or a video file"
)

Name = Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]{1,32}$")]
Resolution = tuple[Annotated[int, Field(ge=16, le=8192)], Annotated[int, Field(ge=16, le=8192)]]


class OpenCVCameraConfig(Section):
    """One entry of ``cameras:`` with ``source: opencv``: a camera ``cv2.VideoCapture`` opens.

    ``device`` is a device index (``0``), a device path (``/dev/video2``), a video file or a
    network stream URL (``rtsp://...``, ``http://...``): the opencv-python-headless wheel
    opens V4L2 devices and, through FFmpeg, files and streams. ``resolution``, ``rate_hz``,
    ``exposure_ms`` and ``gain`` are asked of the device; what it accepted is reported when
    it opens (:attr:`drivers.camera.opencv.OpenCVCamera.settings`). Unset, each is left as
    the device has it (``exposure_ms`` and ``gain`` unset mean automatic).
    """

    name: Name
    source: Literal["opencv"] = "opencv"
    device: int | str = Field(0, description="device index, device path, video file or stream URL")
    backend: Literal["any", "v4l2", "ffmpeg", "gstreamer", "gige"] = Field(
        "any", description="OpenCV's capture backend; gige is refused (no SDK in the wheel)"
    )
    resolution: Resolution | None = Field(None, description="(width, height) asked, px")
    rate_hz: float | None = Field(None, gt=0, le=1000, description="frame rate asked, Hz")
    fourcc: str | None = Field(
        None, pattern=r"^[A-Za-z0-9 ]{4}$", description="pixel format asked (MJPG for USB)"
    )
    exposure_ms: float | None = Field(
        None, gt=0, le=10000, description="manual exposure (ms); unset: automatic exposure"
    )
    gain: float | None = Field(None, ge=0, description="manual gain (device units); unset: auto")
    pace: bool = Field(
        True, description="a video file plays at its frame rate (false: as fast as read)"
    )
    loop: bool = Field(False, description="a video file starts again at its end")
    read_timeout_s: float = Field(
        2.0, gt=0, le=60, description="no frame for this long is a camera fault"
    )
    reconnect_s: tuple[Annotated[float, Field(gt=0)], Annotated[float, Field(gt=0)]] = Field(
        (0.25, 5.0), description="reconnection backoff: first and longest wait, s"
    )

    @field_validator("device")
    @classmethod
    def _device(cls, v: int | str) -> int | str:
        if isinstance(v, str) and v.strip().lower().startswith("gige"):
            raise ValueError(GIGE_UNSUPPORTED)
        if isinstance(v, int) and not 0 <= v <= 255:
            raise ValueError("a device index is between 0 and 255")
        if isinstance(v, str) and not v.strip():
            raise ValueError("give a device index, a device path, a file or a URL")
        return v

    @field_validator("backend")
    @classmethod
    def _backend(cls, v: str) -> str:
        if v == "gige":
            raise ValueError(GIGE_UNSUPPORTED)
        return v

    @model_validator(mode="after")
    def _backoff(self) -> OpenCVCameraConfig:
        first, longest = self.reconnect_s
        if longest < first:
            raise ValueError("reconnect_s: the longest wait must not be below the first")
        return self


class ReplayCameraConfig(Section):
    """One entry of ``cameras:`` with ``source: replay``: a recorded camera played back.

    ``path`` is a recording's directory (``cell record --out DIR``); ``camera`` picks one of
    its cameras (default: this entry's ``name``). ``time: wall`` plays at the recorded
    speed on the wall clock; ``time: virtual`` hands over one frame per frame period of a
    virtual clock, every frame exactly once, as fast as the CPU allows. A replayed cell is
    measurement only: tracking, measurements, latency and telemetry, never motion.
    """

    name: Name
    source: Literal["replay"] = "replay"
    path: str = Field(description="the recording's directory")
    camera: Name | None = Field(None, description="the recorded camera (default: name)")
    time: Literal["wall", "virtual"] = Field(
        "virtual", description="wall: recorded speed; virtual: frame by frame"
    )

    @property
    def recorded(self) -> str:
        """The name of the recorded camera this entry plays."""
        return self.camera or self.name
