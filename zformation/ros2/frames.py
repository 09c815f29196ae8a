"""Odometry in the fleet's shared frame.

A robot's odometry starts wherever its driver was started (often at zero): with
``frame = "odom"`` the pose at which the robot process first hears it is the robot's
configured start pose p0 ([[robots]] or the [fleet] layout), and odometry moves it from
there: p = p0 ⊕ (q0⁻¹ ⊕ q), with q0 the first odometry pose and ⊕ the composition of planar
poses (x, y, θ).
"""

from __future__ import annotations

import math

Pose = tuple[float, float, float]


def compose(a: Pose, b: Pose) -> Pose:
    """a ⊕ b: pose b, given in the frame of pose a, in a's parent frame."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1],
            math.remainder(a[2] + b[2], math.tau))


def inverse(a: Pose) -> Pose:
    """a⁻¹, so that a ⊕ a⁻¹ = (0, 0, 0)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2])


class OdomFrame:
    """Maps odometry poses into the shared frame, anchored at the first one."""

    def __init__(self, start: Pose):
        self.start = start
        self.anchor: Pose | None = None  # p0 ⊕ q0⁻¹, set by the first odometry pose

    def shared(self, odom: Pose) -> Pose:
        if self.anchor is None:
            self.anchor = compose(self.start, inverse(odom))
        return compose(self.anchor, odom)
