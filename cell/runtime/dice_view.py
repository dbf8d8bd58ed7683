"""The dice the cameras see, kept while the robot stands still (teach-by-showing, §3.2).

Whenever the robot stands still (after calibration, each jog and each move) the runtime
hands the newest frame of every camera to :meth:`DiceView.observe`. Per camera it keeps
one *track* per die: the die's last unoccluded view (top-face centre and corners, the
image of its vertical edge, the silhouette area). The gripper hides a die at the grasp
pose, so a track that is not found again is kept while it lies in the gripper's image
region (or is found only partly, with much less area), and dropped otherwise (the die was
taken away).

The same physical die is matched across cameras by its colour, which does not depend on
the view, and among dice of one colour by the order of their image positions from left
to right: cameras on the same side of the table (between 30° and 90° apart, all above
it) see dice spread across the table in the same left-to-right order. Dice of one colour
whose count differs between cameras are not matched (they are reported in the cameras
that agree only). Each matched die gets a label (``die-0``, ...) that it keeps while any
of its tracks lives.

Pure bookkeeping over :func:`cell.vision.dice.find_dice`: no clock, no I/O. Pixels.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from cell.core.types import DiceDetection, FloatArray, Image, MarkerDetection
from cell.vision.dice import DiceConfig, find_dice

__all__ = ["DiceView", "Die", "DieView", "gripper_region"]

_SAME_DIE_PX = 6.0  # a detection this close to a track (px, same colour) is that die
_PARTLY_HIDDEN = 0.7  # a view with less than this fraction of the track's area is occluded


@dataclass(frozen=True)
class DieView:
    """One die in one camera: its last unoccluded view.

    Attributes:
        center: top-face centre (2,) px.
        centroid: the silhouette's centroid (2,) px, the image of the die's centre.
        corners: top-face corners (4, 2) px, clockwise on screen.
        edge: image of a vertical edge, top corner to bottom corner (2,) px, or None.
        area_px: silhouette area, px².
        top_area_px: top-face area, px² (independent of the die's yaw under weak
            perspective: the image of a square of fixed size).
        t: cell time of the view (s).
    """

    center: FloatArray
    centroid: FloatArray
    corners: FloatArray
    edge: FloatArray | None
    area_px: float
    top_area_px: float
    t: float


@dataclass(frozen=True)
class Die:
    """One physical die, matched across cameras.

    Attributes:
        label: the cell's own label (``die-0``...).
        color: the colour's name from the dice finder.
        views: camera name -> its last unoccluded view.
    """

    label: str
    color: str
    views: dict[str, DieView]


@dataclass
class _Track:
    id: int
    color: str
    view: DieView


@dataclass
class DiceView:
    """The dice in view, per camera and matched across cameras; see the module docstring.

    Args:
        cameras: camera names, in the calibration's order.
        config: the dice finder's settings.
    """

    cameras: list[str]
    config: DiceConfig = field(default_factory=DiceConfig)
    _tracks: dict[str, list[_Track]] = field(default_factory=dict)
    _labels: dict[frozenset[tuple[str, int]], str] = field(default_factory=dict)
    _ids: itertools.count[int] = field(default_factory=itertools.count)
    _label_ids: itertools.count[int] = field(default_factory=itertools.count)

    def __post_init__(self) -> None:
        for c in self.cameras:
            self._tracks.setdefault(c, [])

    def observe(
        self,
        images: Mapping[str, tuple[Image, MarkerDetection | None]],
        t: float,
        *,
        holding: bool = False,
    ) -> None:
        """Update the tracks from one still frame per camera (with its marker detection).

        ``holding``: the gripper holds a die, so a die found in the gripper's image region
        is that one, not a die on the table, and starts no track.
        """
        for cam, (image, marker) in images.items():
            if cam not in self._tracks:
                continue
            found = find_dice(image, self.config, exclude=[] if marker is None else [marker])
            region = None if marker is None else gripper_region(np.asarray(marker.points))
            self._tracks[cam] = self._update(self._tracks[cam], found, region, t, holding)

    def _update(
        self,
        tracks: list[_Track],
        found: list[DiceDetection],
        region: FloatArray | None,
        t: float,
        holding: bool,
    ) -> list[_Track]:
        out: list[_Track] = []
        used: set[int] = set()
        for tr in tracks:
            best, dist = None, _SAME_DIE_PX
            for i, d in enumerate(found):
                gap = float(np.linalg.norm(d.center - tr.view.center))
                if i not in used and d.color == tr.color and gap < dist:
                    best, dist = i, gap
            if best is not None:
                used.add(best)
                d = found[best]
                # in the gripper's region even a view a little smaller is partly hidden
                # (a finger in front of the die shifted the taught centroid by 0.7 px,
                # 3 mm): there only a view at least as large replaces the track's
                hidden = region is not None and _inside(region, d.center)
                if d.area_px >= (1.0 if hidden else _PARTLY_HIDDEN) * tr.view.area_px:
                    tr.view = _view(d, t)
                out.append(tr)  # partly hidden: keep the last unoccluded view
            elif region is not None and _inside(region, tr.view.center):
                out.append(tr)  # hidden by the gripper: keep its last view
            # else: gone (taken away)
        for i, d in enumerate(found):
            if i in used:
                continue
            if holding and region is not None and _inside(region, d.center):
                continue  # the die in the fingers
            out.append(_Track(next(self._ids), d.color, _view(d, t)))
        return out

    def forget(self, label: str) -> None:
        """Drop a die's tracks (it was picked up: its views no longer show where it is)."""
        for die_key, lab in list(self._labels.items()):
            if lab == label:
                for cam, tid in die_key:
                    self._tracks[cam] = [tr for tr in self._tracks[cam] if tr.id != tid]
                del self._labels[die_key]

    def dice(self) -> list[Die]:
        """The dice matched across cameras, each with its views; sorted by label.

        A die is reported when every camera that sees any die of its colour agrees on how
        many there are; it has a view from each such camera.
        """
        colors = sorted({tr.color for ts in self._tracks.values() for tr in ts})
        keys: list[tuple[str, frozenset[tuple[str, int]], dict[str, DieView]]] = []
        for color in colors:
            per_cam = {
                cam: sorted(
                    (tr for tr in ts if tr.color == color), key=lambda tr: float(tr.view.center[0])
                )
                for cam, ts in self._tracks.items()
            }
            seen = {c: ts for c, ts in per_cam.items() if ts}
            counts = {len(ts) for ts in seen.values()}
            if len(counts) != 1:
                continue  # the cameras disagree on how many dice of this colour there are
            (n,) = counts
            for j in range(n):
                key = frozenset((cam, ts[j].id) for cam, ts in seen.items())
                keys.append((color, key, {cam: ts[j].view for cam, ts in seen.items()}))
        out: list[Die] = []
        labels: dict[frozenset[tuple[str, int]], str] = {}
        for color, key, views in keys:
            label = next((lab for k, lab in self._labels.items() if k & key), None)
            if label is None or label in labels.values():
                label = f"die-{next(self._label_ids)}"
            labels[key] = label
            out.append(Die(label, color, views))
        self._labels = labels
        return sorted(out, key=lambda d: int(d.label.split("-")[1]))


def gripper_region(marker: FloatArray) -> FloatArray:
    """The image region (x0, y0, x1, y1) px where the gripper may hide a die, from the
    marker's dots (4, 2): the marker's box widened by its width on each side and reaching
    three marker heights below it, where the fingers are."""
    lo, hi = marker.min(axis=0), marker.max(axis=0)
    w, h = hi - lo
    return np.array([lo[0] - w, lo[1] - h, hi[0] + w, hi[1] + 3.0 * h])


def _inside(region: FloatArray, p: FloatArray) -> bool:
    return bool(region[0] <= p[0] <= region[2] and region[1] <= p[1] <= region[3])


def _view(d: DiceDetection, t: float) -> DieView:
    q = np.asarray(d.corners, dtype=float)
    x, y = q[:, 0], q[:, 1]
    top = 0.5 * abs(float(x @ np.roll(y, -1) - y @ np.roll(x, -1)))
    return DieView(
        center=np.asarray(d.center, dtype=float),
        centroid=np.asarray(d.centroid if d.centroid is not None else d.center, dtype=float),
        corners=q,
        edge=None if d.edge is None else np.asarray(d.edge, dtype=float),
        area_px=float(d.area_px),
        top_area_px=top,
        t=t,
    )
