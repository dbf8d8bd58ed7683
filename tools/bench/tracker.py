"""The tracker measured against the simulated cell's ground truth (``cell bench tracker``).

Not part of the control path: this module drives the simulator (imported lazily), renders
real images of the cell and compares :class:`cell.vision.marker.MarkerTracker`'s points with the
exact pinhole projections of the dot centres (``SimCell.truth()["marker_px"]``).

- :func:`accuracy`: random reachable tool poses, joints perturbed around the home pose,
  kept when the marker is in view of every camera and faces it within ``facing_deg``;
  detection rate and point errors (px).
- :func:`false_detections`: images without the marker (the tool turned away) and with blue
  and red clutter on the table; counts detections, all of which are false.
- :func:`speed`: median ms per frame, one OpenCV thread, for a full-frame search and for
  ROI tracking, at a given resolution.

The sim's ``noise_px`` moves each dot's *rendered* image by N(0, noise_px²) px per axis,
while its ground truth stays noise-free; so with noise the error measured here includes
that jitter, and a perfect tracker would show a mean error of noise_px·√(π/2).
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from cell.core.types import FloatArray, Image
from cell.vision.marker import MarkerTracker, TrackerConfig

if TYPE_CHECKING:
    from drivers.sim import SceneConfig, SimCell

__all__ = [
    "AccuracyFigures",
    "accuracy",
    "bench_tracker",
    "clutter_objects",
    "false_detections",
    "reachable_poses",
    "rotation_sweep",
    "scene_with",
    "speed",
]

# Joint perturbation around the home pose (deg): J1..J3 move the tool around, J4..J6 turn,
# tilt and roll the marker.
POSE_SPAN_DEG: tuple[float, ...] = (15.0, 10.0, 10.0, 40.0, 25.0, 40.0)


@dataclass
class AccuracyFigures:
    """Tracker accuracy over a set of frames.

    Attributes:
        frames: images with the marker in view.
        detected: frames with a detection.
        errors_px: per-point distances (px) to the ground truth, for the detected frames.
        failures: ``camera: reason`` of each missed frame.
    """

    frames: int = 0
    detected: int = 0
    errors_px: list[float] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)

    @property
    def rate(self) -> float:
        """Detection rate, 0..1."""
        return self.detected / self.frames if self.frames else float("nan")

    @property
    def mean_px(self) -> float:
        """Mean point error, px."""
        return float(np.mean(self.errors_px)) if self.errors_px else float("nan")

    @property
    def max_px(self) -> float:
        """Largest point error, px."""
        return float(np.max(self.errors_px)) if self.errors_px else float("nan")

    def percentile_px(self, q: float) -> float:
        """The ``q``-th percentile of the point error, px."""
        return float(np.percentile(self.errors_px, q)) if self.errors_px else float("nan")


def scene_with(
    *,
    noise_px: float | None = None,
    resolution: tuple[int, int] | None = None,
    brightness: float | None = None,
    objects: Sequence[dict[str, Any]] | None = None,
) -> SceneConfig:
    """The default scene with every camera's ``noise_px`` / ``resolution`` / ``brightness``
    replaced, and ``objects`` (scene-file entries) in place of the default dice when given."""
    from drivers.sim import SceneConfig, load_scene

    data = load_scene(None).model_dump()
    for cam in data["cameras"]:
        if noise_px is not None:
            cam["noise_px"] = noise_px
        if resolution is not None:
            cam["resolution"] = resolution
        if brightness is not None:
            cam["brightness"] = brightness
    if objects is not None:
        data["world"]["objects"] = [dict(o) for o in objects]
    # Validated as a whole, so object placement is checked as for a scene file.
    return SceneConfig.model_validate(data)


def _facing_deg(truth: dict[str, Any], camera: str) -> float:
    """Angle (deg) between the marker's normal and the direction to ``camera``."""
    to_cam = truth["cameras"][camera]["pose"][:3, 3] - truth["marker_world"].mean(axis=0)
    cos = float(truth["marker_normal"] @ to_cam) / float(np.linalg.norm(to_cam))
    return math.degrees(math.acos(max(-1.0, min(1.0, cos))))


def reachable_poses(
    cell: SimCell,
    n: int,
    rng: np.random.Generator,
    *,
    facing_deg: float = 55.0,
    span_deg: Sequence[float] = POSE_SPAN_DEG,
    max_tries: int = 50,
) -> list[FloatArray]:
    """``n`` joint vectors (rad) near home with the marker in view of, and facing, every
    camera (within ``facing_deg``). Leaves the cell at the last pose tried."""
    span = np.radians(np.asarray(span_deg, dtype=np.float64))
    lo, hi = cell.joint_limits
    out: list[FloatArray] = []
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > max_tries * n:
            raise RuntimeError(f"only {len(out)} of {n} poses with the marker in view")
        q = np.clip(cell.home_q + rng.uniform(-1.0, 1.0, 6) * span, lo, hi)
        cell.set_joints(q)
        truth = cell.truth()
        if all(
            truth["marker_in_view"][c] and _facing_deg(truth, c) <= facing_deg
            for c in cell.camera_names
        ):
            out.append(q)
    return out


def accuracy(
    scene: SceneConfig,
    n_poses: int,
    *,
    seed: int = 0,
    config: TrackerConfig | None = None,
    track: bool = False,
) -> AccuracyFigures:
    """Detection rate and point errors over ``n_poses`` random poses × every camera.

    With ``track`` each camera keeps one tracker over the poses (ROI and continuity in
    play, though the poses jump); otherwise every frame gets a fresh tracker.
    """
    from drivers.sim import SimCell

    figures = AccuracyFigures()
    with SimCell.from_scene(scene, seed=seed) as cell:
        rng = np.random.default_rng(seed)
        trackers = {c: MarkerTracker(config) for c in cell.camera_names}
        for q in reachable_poses(cell, n_poses, rng):
            cell.set_joints(q)
            truth = cell.truth()
            for cam in cell.camera_names:
                tracker = trackers[cam] if track else MarkerTracker(config)
                det = tracker.detect(cell.render(cam))
                figures.frames += 1
                if det is None:
                    figures.failures.append(f"{cam}: {tracker.last_failure}")
                    continue
                figures.detected += 1
                err = np.linalg.norm(det.points - truth["marker_px"][cam], axis=1)
                figures.errors_px.extend(float(e) for e in err)
    return figures


def rotation_sweep(
    joint_deg: Sequence[float] = tuple(range(-80, 81, 5)), *, joint: int = 3, seed: int = 0
) -> tuple[AccuracyFigures, float]:
    """Turn one joint (J4 by default, which rolls the marker in the image) through
    ``joint_deg`` from home, one tracker per camera throughout (ROI and continuity in
    play); returns the accuracy and the largest in-image rotation of the marker (deg)."""
    from drivers.sim import SimCell

    figures = AccuracyFigures()
    largest = 0.0
    with SimCell.from_scene(scene_with(noise_px=0.0), seed=seed) as cell:
        trackers = {c: MarkerTracker() for c in cell.camera_names}
        for a in joint_deg:
            q = cell.home_q.copy()
            q[joint] += math.radians(a)
            cell.set_joints(q)
            truth = cell.truth()
            for cam in cell.camera_names:
                px = truth["marker_px"][cam]
                top = px[1] - px[0]
                largest = max(largest, abs(math.degrees(math.atan2(top[1], top[0]))))
                det = trackers[cam].detect(cell.render(cam))
                figures.frames += 1
                if det is None:
                    figures.failures.append(f"{cam} at {a}°: {trackers[cam].last_failure}")
                    continue
                figures.detected += 1
                err = np.linalg.norm(det.points - px, axis=1)
                figures.errors_px.extend(float(e) for e in err)
    return figures, largest


def clutter_objects(rng: np.random.Generator, n: int = 8) -> list[dict[str, Any]]:
    """Blue and red boxes on the table (scene-file entries), spread on a grid so that none
    overlap: marker-sized blue slabs, dot-sized red cubes, red slabs, blue cubes, and blue
    slabs carrying four red 14 mm cubes in a rectangle (a marker with the wrong shape)."""
    kinds = [
        ("blue", (0.12, 0.08, 0.012)),
        ("blue", (0.06, 0.06, 0.06)),
        ("red", (0.014, 0.014, 0.014)),
        ("red", (0.03, 0.03, 0.03)),
        ("red", (0.10, 0.06, 0.01)),
        ("blue", (0.04, 0.04, 0.04)),
        ("fake", (0.12, 0.08, 0.012)),
    ]
    xs = np.linspace(0.6, 1.3, 4)
    ys = np.linspace(-0.55, 0.55, 5)
    cells = [(x, y) for x in xs for y in ys]
    picks = rng.choice(len(cells), size=n, replace=False)
    out: list[dict[str, Any]] = []
    for i, k in enumerate(picks):
        colour, size = kinds[int(rng.integers(len(kinds)))]
        x, y = cells[int(k)]
        x += float(rng.uniform(-0.04, 0.04))
        yaw = float(rng.uniform(-90.0, 90.0))
        z = 0.40 + size[2] / 2
        out.append(
            {
                "name": f"clutter{i}",
                "kind": "clutter",
                "size_m": list(size),
                "color": "blue" if colour == "fake" else colour,
                "position": [x, float(y), z],
                "yaw_deg": yaw,
            }
        )
        if colour == "fake":
            c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
            for j, (du, dv) in enumerate(
                ((-0.04, -0.022), (0.04, -0.022), (0.04, 0.022), (-0.04, 0.022))
            ):
                out.append(
                    {
                        "name": f"clutter{i}dot{j}",
                        "kind": "clutter",
                        "size_m": 0.014,
                        "color": "red",
                        "position": [x + c * du - s * dv, float(y) + s * du + c * dv, z + 0.0135],
                        "yaw_deg": yaw,
                    }
                )
    return out


def false_detections(
    n_images: int, *, seed: int = 0, config: TrackerConfig | None = None
) -> tuple[int, int]:
    """(images, detections) on images without the marker: the tool turned away (J1 by
    ±60..120°, or J6 by 180°), blue and red clutter on the table. Every detection is false."""
    from drivers.sim import SimCell

    rng = np.random.default_rng(seed)
    images = 0
    detections = 0
    scenes = 0
    while images < n_images:
        scene = scene_with(objects=clutter_objects(rng))
        scenes += 1
        with SimCell.from_scene(scene, seed=seed + scenes) as cell:
            trackers = {c: MarkerTracker(config) for c in cell.camera_names}
            for _ in range(10):
                q = cell.home_q + np.radians(rng.uniform(-5.0, 5.0, 6))
                if rng.random() < 0.5:
                    q[0] += math.radians(rng.choice([-1.0, 1.0]) * rng.uniform(60.0, 120.0))
                else:
                    q[5] += math.pi
                cell.set_joints(q)
                truth = cell.truth()
                for cam in cell.camera_names:
                    if truth["marker_in_view"][cam]:
                        continue  # the marker still shows: not a marker-free image
                    images += 1
                    detections += int(trackers[cam].detect(cell.render(cam)) is not None)
    return images, detections


@contextmanager
def _one_thread() -> Iterator[None]:
    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def _median_ms(fn: Any, repeats: int = 7) -> float:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(samples)


def speed(resolution: tuple[int, int], n_frames: int = 40, *, seed: int = 0) -> dict[str, float]:
    """Median ms per frame (one OpenCV thread) on rendered frames at ``resolution``:
    ``full_ms`` for a full-frame search, ``roi_ms`` for ROI tracking, ``lost_ms`` for a
    frame without the marker (the cost of a full search that finds nothing), and the
    baseline ``bare_ms``: one bare ``cv2.inRange`` + ``cv2.findContours`` pass over the
    same frames (a fixed blue range in BGR), the least a colour-blob tracker does."""
    from drivers.sim import SimCell

    frames: list[Image] = []
    away: list[Image] = []
    with SimCell.from_scene(scene_with(resolution=resolution), seed=seed) as cell:
        rng = np.random.default_rng(seed)
        poses = reachable_poses(cell, n_frames // len(cell.camera_names) + 1, rng)
        for q in poses:
            cell.set_joints(q)
            frames.extend(cell.render(c) for c in cell.camera_names)
        q = cell.home_q.copy()
        q[5] += math.pi
        cell.set_joints(q)
        away.extend(cell.render(c) for c in cell.camera_names)
    full, roi, lost, bare = [], [], [], []
    tracker = MarkerTracker()
    with _one_thread():
        for img in frames[:n_frames]:
            bare.append(_median_ms(lambda img=img: _bare_pass(img)))

            def full_search(img: Image = img) -> None:
                tracker.reset()
                tracker.detect(img)

            full.append(_median_ms(full_search))
            tracker.detect(img)  # the ROI now sits on this frame's marker
            roi.append(_median_ms(lambda img=img: tracker.detect(img)))
        for img in away:
            lost.append(_median_ms(lambda img=img: tracker.detect(img)))
    return {
        "full_ms": statistics.median(full),
        "roi_ms": statistics.median(roi),
        "lost_ms": statistics.median(lost),
        "bare_ms": statistics.median(bare),
    }


_BLUE_LO = np.array([100, 0, 0], dtype=np.uint8)
_BLUE_HI = np.array([255, 90, 90], dtype=np.uint8)


def _bare_pass(img: Image) -> int:
    """One ``cv2.inRange`` + ``cv2.findContours`` pass: the tracker's baseline."""
    mask = cv2.inRange(img, _BLUE_LO, _BLUE_HI)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return len(contours)


def bench_tracker(quick: bool = False) -> dict[str, Any]:
    """Accuracy (≥ 200 poses × 2 cameras), false detections (≥ 100 images) and speed at
    640×480 and 320×240 against the simulated cell; prints the figures and the targets.
    Speed is printed beside a bare ``cv2.inRange`` + ``cv2.findContours`` pass on the same
    frames. ``quick``: 20 poses, 10 images, a coarser J4 sweep and 8 frames per speed."""
    figures: dict[str, Any] = {}
    t0 = time.perf_counter()
    n_poses, n_images = (20, 10) if quick else (200, 100)
    clean = accuracy(scene_with(noise_px=0.0), n_poses, seed=1)
    noisy = accuracy(scene_with(noise_px=0.5), n_poses, seed=2)
    images, false = false_detections(n_images, seed=3)
    sweep, turned = rotation_sweep(tuple(range(-80, 81, 20))) if quick else rotation_sweep()
    n_frames = 8 if quick else 40
    speeds = {res: speed(res, n_frames) for res in ((640, 480), (320, 240))}
    for name, acc in (("clean", clean), ("noise_0.5", noisy)):
        figures[f"{name}_frames"] = acc.frames
        figures[f"{name}_rate"] = acc.rate
        figures[f"{name}_mean_px"] = acc.mean_px
        figures[f"{name}_max_px"] = acc.max_px
        figures[f"{name}_p99_px"] = acc.percentile_px(99.0)
    figures["sweep_rate"] = sweep.rate
    figures["sweep_max_px"] = sweep.max_px
    figures["sweep_rotation_deg"] = turned
    figures["false_images"] = images
    figures["false_detections"] = false
    for (w, h), s in speeds.items():
        for k, v in s.items():
            figures[f"{k}_{w}x{h}"] = v
    ideal = 0.5 * math.sqrt(math.pi / 2.0)
    print(f"poses: joints around home ± {POSE_SPAN_DEG} deg, marker facing each camera ≤ 55°")
    print(f"no noise   : {clean.frames} frames, detected {100 * clean.rate:6.2f} %   (≥ 99 %)")
    print(f"             mean {clean.mean_px:.3f} px (≤ 0.15), max {clean.max_px:.3f} px (≤ 0.5),"
          f" p99 {clean.percentile_px(99):.3f} px")  # fmt: skip
    print(f"noise 0.5  : {noisy.frames} frames, detected {100 * noisy.rate:6.2f} %")
    print(f"             mean {noisy.mean_px:.3f} px (target ≤ 0.3; the sim's jitter alone"
          f" gives {ideal:.3f}), max {noisy.max_px:.3f} px")  # fmt: skip
    print(f"J4 ±80°    : marker turned up to {turned:.0f}° in the image, detected"
          f" {100 * sweep.rate:.1f} %, max {sweep.max_px:.3f} px"
          f" ({'order kept' if sweep.max_px < 1.0 else 'order lost'})")  # fmt: skip
    print(f"no marker  : {false} detections in {images} images   (target 0)")
    for (w, h), s in speeds.items():
        target = "≤ 1.5" if w == 640 else "≤ 0.5"
        print(f"{w}×{h}    : full frame {s['full_ms']:.3f} ms, ROI {s['roi_ms']:.3f} ms,"
              f" lost {s['lost_ms']:.3f} ms per frame, one thread  ({target} ms)")  # fmt: skip
        figures[f"full_ratio_{w}x{h}"] = s["full_ms"] / s["bare_ms"]
        figures[f"roi_ratio_{w}x{h}"] = s["roi_ms"] / s["bare_ms"]
        print(f"             baseline: bare inRange + findContours {s['bare_ms']:.3f} ms;"
              f" full frame {s['full_ms'] / s['bare_ms']:.1f}×, ROI"
              f" {s['roi_ms'] / s['bare_ms']:.1f}× it")  # fmt: skip
    for f in (clean.failures + noisy.failures)[:5]:
        print(f"missed     : {f}")
    print(f"(bench took {time.perf_counter() - t0:.0f} s)")
    return figures
