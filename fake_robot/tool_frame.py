"""The tool's pose from the axes' true counts: what a held object is carried by.

The tool point is `ArmModel.link_points`' last point (the collision check's own kinematics);
its axes are what the link points cannot give: x along the gripper (the approach), y the
wrist-pitch axis turned by the wrist roll, z = x × y. An object keeps its pose in this frame
from the moment it is grasped.
"""

from __future__ import annotations

import numpy as np

from drivers.labvolt5250.model import AXES, JOINTS, Calibration


def joint_angles_deg(cal: Calibration, true_counts: np.ndarray) -> np.ndarray:
    """(N, 5) angles in JOINTS order (base, shoulder, elbow, wrist pitch, wrist roll; degrees,
    absolute as the calibration gives them) of true counts (N, 6) in controller order."""
    counts = np.asarray(true_counts, dtype=float).reshape(-1, len(AXES))
    return np.column_stack(
        [
            counts[:, AXES.index(name)] / cal.axis(name).counts_per_unit
            + cal.axis(name).value_at_zero
            for name in JOINTS
        ]
    )


def tool_axes(angles_deg: np.ndarray) -> np.ndarray:
    """(N, 3, 3): the tool frame's axes (columns) in the base frame, of angles (N, 5) in
    JOINTS order."""
    a = np.radians(np.asarray(angles_deg, dtype=float).reshape(-1, len(JOINTS)))
    base, pitch, roll = a[:, 0], a[:, 3], a[:, 4]
    zero = np.zeros_like(base)
    approach = np.column_stack(
        [np.cos(pitch) * np.cos(base), np.cos(pitch) * np.sin(base), np.sin(pitch)]
    )
    side = np.column_stack([-np.sin(base), np.cos(base), zero])  # the wrist-pitch axis
    up = np.cross(approach, side)
    cr, sr = np.cos(roll)[:, None], np.sin(roll)[:, None]
    frame: np.ndarray = np.stack(
        [approach, cr * side + sr * up, cr * up - sr * side], axis=2
    )  # (N, 3 rows, 3 columns)
    return frame
