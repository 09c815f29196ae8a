"""The state keys' cells (zformation.net.cells): who hears whom."""

from __future__ import annotations

import math

from hypothesis import given
from hypothesis import strategies as st

from zformation.net.cells import cell_of, hears, pose_cell, subscription, window

CELLS = st.tuples(st.integers(-5, 5), st.integers(-5, 5))
COORD = st.floats(-50.0, 50.0)


@given(listener=CELLS, speaker=CELLS)
def test_a_robot_hears_the_cells_of_its_window(listener, speaker):
    assert hears(listener, speaker) == (speaker in window(listener))
    assert len(window(listener)) == 9


@given(x=COORD, y=COORD, theta=st.floats(-4.0, 4.0), offset=st.floats(0.0, 1.0),
       side=st.floats(0.5, 10.0))
def test_the_cell_of_a_pose_is_that_of_its_offset_point(x, y, theta, offset, side):
    """Eq. (16): p = (x + l cos θ, y + l sin θ)."""
    point = (x + offset * math.cos(theta), y + offset * math.sin(theta))
    assert pose_cell((x, y, theta), offset, side) == cell_of(*point, side)


@given(x=COORD, y=COORD, dx=st.floats(-1.0, 1.0), dy=st.floats(-1.0, 1.0),
       side=st.floats(1.0, 10.0), margin=st.floats(0.0, 2.0))
def test_a_subscription_holds_the_window_of_every_point_within_the_margin(x, y, dx, dy,
                                                                          side, margin):
    near = cell_of(x + dx * margin, y + dy * margin, side)
    assert window(near) <= subscription(x, y, side, margin)
