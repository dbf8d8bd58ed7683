"""Kept only for the README's doctest ``from cell.vision.tracker import alpha_lower_bound``.

The tracker is :mod:`cell.vision.marker` (MarkerTracker), :mod:`cell.vision.filter`
(MarkerFilter, alpha_lower_bound) and :mod:`cell.vision.dice` (find_dice). Delete this module
once the README imports ``alpha_lower_bound`` from :mod:`cell.vision.filter`.
"""

from cell.vision.filter import alpha_lower_bound

__all__ = ["alpha_lower_bound"]
