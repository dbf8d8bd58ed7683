"""The seeds of :mod:`tools.scenes` fixed before any tuning (issue 24).

``TUNE_SEEDS`` are the scenes a change may be tuned and measured on; ``HOLDOUT_SEEDS``
are kept for the final figures, never looked at while tuning.
"""

from __future__ import annotations

from typing import Final

TUNE_SEEDS: Final = tuple(range(1000, 1020))
"""Twenty scenes to tune and measure on."""

HOLDOUT_SEEDS: Final = tuple(range(5000, 5010))
"""Ten scenes nobody tuned on: the "did not tune on" figures come from these only."""
