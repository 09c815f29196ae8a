"""Spatial cells of the state keys: who can hear whose state (the wire protocol's cells).

A robot publishes its state in the cell of its offset point p_i (side s ≥ c, the
interaction range of eq. 1) and hears the 3 × 3 cells around its own. Any j with
‖p_j − p_i‖ < c ≤ s lies in that window, so N_i^α is always heard, and the states a robot
receives depend on the fleet's density, not its size. Pure: the world, the robots and the
batch simulation all decide with these functions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache

Cell = tuple[int, int]


def cell_of(x: float, y: float, side: float) -> Cell:
    """The cell (⌊x/s⌋, ⌊y/s⌋) of a point."""
    return math.floor(x / side), math.floor(y / side)


@lru_cache(maxsize=1 << 16)
def window(cell: Cell) -> frozenset[Cell]:
    """The 3 × 3 cells around `cell`: whose states a robot in `cell` uses."""
    cx, cy = cell
    return frozenset((cx + dx, cy + dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1))


def hears(listener: Cell, speaker: Cell) -> bool:
    """Whether a robot in `listener` uses a state published in `speaker`."""
    return -1 <= listener[0] - speaker[0] <= 1 and -1 <= listener[1] - speaker[1] <= 1


def subscription(x: float, y: float, side: float, margin: float) -> frozenset[Cell]:
    """The cells a robot at (x, y) subscribes to: the window of every cell within `margin`
    (Chebyshev) of it, so that the window it needs next tick, after moving less than
    `margin`, is declared a tick ahead (a declaration made before our command reaches the
    router before anything published after that command's effects)."""
    return _block(cell_of(x - margin, y - margin, side), cell_of(x + margin, y + margin, side))


@lru_cache(maxsize=1 << 16)
def _block(lo: Cell, hi: Cell) -> frozenset[Cell]:
    """The cells from lo to hi and one around."""
    return frozenset((cx, cy) for cx in range(lo[0] - 1, hi[0] + 2)
                     for cy in range(lo[1] - 1, hi[1] + 2))


def pose_cell(pose: Sequence[float], offset: float, side: float) -> Cell:
    """The cell of a robot's offset point p = (x + l cos θ, y + l sin θ) (eq. 16): where
    it publishes its state. The world, the robots and the batch run all call this one."""
    x, y, theta = pose[0], pose[1], pose[2]
    return (math.floor((x + offset * math.cos(theta)) / side),
            math.floor((y + offset * math.sin(theta)) / side))  # cell_of, inline: hot
