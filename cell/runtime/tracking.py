"""The tracker stage of one camera: ``MarkerTracker`` then ``MarkerFilter``.

Glue between the pure vision layer (:mod:`cell.vision.marker`, :mod:`cell.vision.filter`)
and the runtime's pipeline: it turns a frame into (raw detection, filtered points or None,
rejected?). Filtered points are given only for frames the filter accepted; a held value
after an outlier is not a new measurement, so the runtime's staleness check sees it age.

Both stages are configured from the config's ``tracker`` section: the tracker from
``tracker.marker`` (the dot layout included), the filter from ``tracker.filter``. The
filter's reference is the marker's dot layout, so its affine-consistency bound
(``tracker.filter.max_affine_px``) applies from the first frame, before any calibration,
and is the same for every calibration: a detection that is not an affine image of the
layout to within that many px is refused.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cell.config import CellConfig
from cell.core.types import FloatArray, Frame, MarkerDetection
from cell.vision.filter import MarkerFilter
from cell.vision.marker import MarkerTracker

StageResult = tuple[MarkerDetection | None, FloatArray | None, bool]


def build_detector(
    config: CellConfig, camera: str, *, camera_rate_hz: float
) -> Callable[[Frame], StageResult]:
    """A detect-and-filter callable for ``camera``, configured from ``config.tracker``.

    Args:
        config: the cell's config; ``tracker`` and ``control.rate_hz`` are read.
        camera: the camera's name (for the error message).
        camera_rate_hz: the camera's frame rate (Hz), for the bound on α.

    Raises:
        ConfigError: key ``tracker.filter.alpha``, when α is below the thesis's eq. 3.39
            bound ``control.rate_hz / camera_rate_hz``.
    """
    t = config.tracker
    t.filter.check_rates(config.control.rate_hz, camera_rate_hz, camera=camera)
    tracker = MarkerTracker(t.marker)
    filt = MarkerFilter(t.filter, reference=np.asarray(t.marker.dots, dtype=np.float64))

    def process(frame: Frame) -> StageResult:
        det = tracker.detect(frame.image)
        out = filt.update(det)
        if det is None:
            return None, None, False
        if filt.status in ("accepted", "restarted") and out is not None:
            return det, np.asarray(out.points, dtype=np.float64), False
        return det, None, True

    return process
