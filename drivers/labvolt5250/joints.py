"""The arm's axis and joint names: the one definition, in a module light enough for the
command line to import while it builds its parser (the model pulls in numpy and pydantic)."""

from __future__ import annotations

# Controller order of the six axes, as in its `P` line and `RUN` command.
AXES: tuple[str, ...] = ("gripper", "wrist_roll", "wrist_pitch", "elbow", "shoulder", "base")
# The five joints in the order people name them (base outwards).
JOINTS: tuple[str, ...] = ("base", "shoulder", "elbow", "wrist_pitch", "wrist_roll")
# The four that move the tool point (the planner's joints; the roll only turns the tool).
TOOL_JOINTS: tuple[str, ...] = JOINTS[:4]
