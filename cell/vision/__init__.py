"""Pure image processing (numpy and OpenCV; no drivers, no I/O), after thesis §3.7.

- :mod:`cell.vision.marker`: :class:`~cell.vision.marker.MarkerTracker`, an image in and the
  marker's four sub-pixel dot centres out; :class:`~cell.vision.marker.TrackerConfig` (the
  config's ``tracker.marker``, the dot layout included); :func:`~cell.vision.marker.order_dots`.
- :mod:`cell.vision.filter`: :class:`~cell.vision.filter.MarkerFilter`, the per-camera
  outlier, affine-consistency and averaging stage; :class:`~cell.vision.filter.FilterConfig`
  (``tracker.filter``); :func:`~cell.vision.filter.alpha_lower_bound` (eq. 3.39).
- :mod:`cell.vision.dice`: :func:`~cell.vision.dice.find_dice` and
  :class:`~cell.vision.dice.DiceConfig`, for teach-by-showing.
- :mod:`cell.vision.image`: the strict input check shared by both finders, and their
  polygon helpers; :mod:`cell.vision.settings`: the settings' base model.

Errors::

    ValueError
     └── ImageError       an input that is not an H×W×3 BGR uint8 image
    CellError
     └── ConfigError      a tracker, filter or dice setting out of range (key named)
"""
