"""The camera commands' parsers: ``cell record``, ``cell replay``, ``cell cameras`` and
``cell cameras snapshot`` (the work is in :mod:`tools.cameras`, imported when one runs,
so that every other ``cell`` command starts without OpenCV and the config models).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

#: the codecs ``cell record`` offers (:data:`drivers.camera.recording.CODECS`).
CODEC_NAMES = ("MJPG", "FFV1", "mp4v")


def _cmd_record(args: argparse.Namespace) -> int:
    from cell.config import load_config
    from cell.core.errors import CellError
    from tools.cameras import record

    try:
        config = load_config(args.config)
        summary = record(
            config, args.out, seconds=args.seconds, codec=args.codec, wiggle_deg=args.wiggle
        )
    except CellError as exc:
        print(f"cell record: {exc.message}", file=sys.stderr)
        return 2
    for name, n in summary.frames.items():
        fault = f", {summary.faults[name]} capture faults" if summary.faults[name] else ""
        print(f"{name}: {n} frames{fault}")
    print(summary.out)
    return 0


def _cmd_cameras(args: argparse.Namespace) -> int:
    from cell.config import load_config
    from cell.core.errors import CellError
    from tools.cameras import list_devices, snapshot

    if getattr(args, "cameras_command", None) == "snapshot":
        try:
            written = snapshot(load_config(args.config), args.out)
        except CellError as exc:
            print(f"cell cameras snapshot: {exc.message}", file=sys.stderr)
            return 2
        for path, lines in written:
            for line in lines:
                print(line, file=sys.stderr)
            print(path)
        return 0
    devices = list_devices()
    usable = [d for d in devices if d.opened]
    for d in devices:
        if d.opened:
            res = ", ".join(f"{w}x{h}" for w, h in d.resolutions) or "none of the probed"
            fps = f", {d.rate_hz:g} Hz" if d.rate_hz else ""
            print(f"{d.device}: {d.backend}{fps}; resolutions {res}")
        else:
            print(f"{d.device}: not usable ({d.note})")
    if not usable:
        print(
            "no camera that OpenCV can open on this machine (no V4L2 device answers); "
            "video files and stream URLs still work as device:"
        )
    return 0


def add_commands(sub: Any) -> None:
    """Add ``record`` and ``cameras`` to the ``cell`` command's sub-parsers."""
    rec = sub.add_parser("record", help="record every camera of a config to videos + sidecars")
    rec.add_argument("--out", required=True, help="directory of the recording")
    rec.add_argument("--seconds", type=float, default=5.0, help="how long (s; default 5)")
    rec.add_argument("--config", metavar="F", help="cell YAML file (default: built-in cell)")
    rec.add_argument("--codec", choices=list(CODEC_NAMES), default="MJPG", help="video codec")
    rec.add_argument(
        "--wiggle",
        type=float,
        default=0.0,
        metavar="DEG",
        help="simulated arm only: move J1, J4-J6 slowly about home by DEG degrees",
    )
    rec.set_defaults(func=_cmd_record)
    rep = sub.add_parser(
        "replay", help="replay a recording (measurement only) and report tracking and error"
    )
    rep.add_argument("dir", help="the recording's directory (cell record --out)")
    rep.add_argument(
        "--time",
        choices=["virtual", "wall"],
        default="virtual",
        help="virtual: frame by frame, fast; wall: at the recorded speed (latency measured)",
    )
    rep.set_defaults(func=_cmd_replay)
    cams = sub.add_parser("cameras", help="list the cameras OpenCV opens; snapshot a config's")
    cams.set_defaults(func=_cmd_cameras, cameras_command=None)
    cams_sub = cams.add_subparsers(dest="cameras_command", metavar="ACTION")
    snap = cams_sub.add_parser("snapshot", help="write one PNG per configured camera")
    snap.add_argument("--out", required=True, help="directory for <camera>.png")
    snap.add_argument("--config", metavar="F", help="cell YAML file (default: built-in cell)")
    snap.set_defaults(func=_cmd_cameras)


def _cmd_replay(args: argparse.Namespace) -> int:
    from cell.core.errors import CellError
    from tools.cameras import replay_report

    try:
        reports = replay_report(args.dir, time_mode=args.time)
    except CellError as exc:
        print(f"cell replay: {exc.message}", file=sys.stderr)
        return 2
    for r in reports:
        lat = (
            ""
            if r.latency_ms is None
            else (
                f", arrival→tracked {r.latency_ms[0]:.1f} ms median, {r.latency_ms[1]:.1f} ms p95"
            )
        )
        err = (
            ""
            if r.error_px is None
            else (
                f", dots vs truth {r.error_px[0]:.3f} px median, {r.error_px[1]:.3f} p95, "
                f"{r.error_px[2]:.3f} max"
            )
        )
        print(
            f"{r.camera}: {r.tracked} of {r.recorded} frames tracked, marker in "
            f"{r.found:.1%}{lat}{err}"
        )
    return 0
