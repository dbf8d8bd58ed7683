"""The simulated cell's physics rate: one definition for the world, its drivers and workers."""

from __future__ import annotations

from typing import Final

PHYSICS_HZ: Final = 240
"""Physics steps per second of the cell's clock."""

DT: Final = 1.0 / PHYSICS_HZ
"""One physics step, s."""
