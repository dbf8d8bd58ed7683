"""The tracker stage of one camera: ``MarkerTracker`` then ``MarkerFilter``.

Glue between the pure vision layer (:mod:`cell.vision.marker`, :mod:`cell.vision.filter`)
and the runtime's pipeline: it turns a frame into (raw detection, filtered points or None,
rejected?). Filtered points are given only for frames the filter accepted; a held value
after an outlier is not a new measurement, so the runtime's staleness check sees it age.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cell.config import CellConfig
from cell.core.types import FloatArray, Frame, MarkerDetection
from cell.vision.filter import FilterConfig, MarkerFilter
from cell.vision.marker import MarkerTracker, TrackerConfig

StageResult = tuple[MarkerDetection | None, FloatArray | None, bool]


def build_detector(config: CellConfig, camera: str) -> Callable[[Frame], StageResult]:
    """A detect-and-filter callable for ``camera``, configured from ``config.tracker``."""
    t = config.tracker
    tracker = MarkerTracker(TrackerConfig())
    filt = MarkerFilter(
        FilterConfig(alpha=t.alpha, max_jump_px=t.max_jump_px, max_affine_px=t.max_affine_px)
    )

    def process(frame: Frame) -> StageResult:
        det = tracker.detect(frame.image)
        out = filt.update(det)
        if det is None:
            return None, None, False
        if filt.status in ("accepted", "restarted") and out is not None:
            return det, np.asarray(out.points, dtype=np.float64), False
        return det, None, True

    return process
