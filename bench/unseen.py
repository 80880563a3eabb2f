"""The planner on scenes it never saw: 40 random scenes of issue 9, against OMPL and the best
known path.

    .venv/bin/python bench/unseen.py              # full run (several minutes)
    .venv/bin/python bench/unseen.py --quick      # 8 scenes, fewer runs: a smoke run

The scene family (its own generator and seed, `scenes()`): start and goal 30+ cm apart in
x 20-50, y -35..35, z 12-35 cm, both reachable with the tool pointing down; 30 scenes with
2-5 spheres of 3-7 cm diameter crowding the straight line, 10 with 6-10 spheres of 5-10 cm
scattered around it; every sphere keeps clear of the arm at start and goal.
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import numpy as np
from numpy.typing import NDArray

from drivers.labvolt5250.model import ArmModel, IKError
from planner import clearance
from planner.scene import PlannerSettings, Scene, Sphere

FloatArray = NDArray[np.float64]

SCENE_SEED = 9  # issue 9
CROWDED, SCATTERED = 30, 10
LOW, HIGH = np.array([20.0, -35.0, 12.0]), np.array([50.0, 35.0, 35.0])
MIN_SPAN_CM = 30.0
ENDPOINT_ARM_CLEARANCE_CM = 1.0  # every sphere this far from the arm's links at start and goal


def _arm_clear_at(arm: ArmModel, xyz: FloatArray, spheres: list[Sphere]) -> bool:
    """The arm at xyz (pitch -90) keeps ENDPOINT_ARM_CLEARANCE_CM from every sphere."""
    (pose,) = arm.ik(xyz, -90.0)[:1]
    lp = arm.link_points(pose.as_array()[None])
    r = arm.radii
    lr = np.array([r.upper_arm_cm, r.forearm_cm, r.gripper_cm])
    centers = np.array([s.center_cm for s in spheres])
    radii = np.array([s.radius_cm for s in spheres])
    clr = clearance.capsule_sphere_clearance(lp[:, :-1], lp[:, 1:], lr, centers, radii)
    return bool(clr.min() >= ENDPOINT_ARM_CLEARANCE_CM)


def _endpoints(arm: ArmModel, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    while True:
        a, b = rng.uniform(LOW, HIGH), rng.uniform(LOW, HIGH)
        if np.linalg.norm(b - a) < MIN_SPAN_CM:
            continue
        try:
            arm.ik(a, -90.0)
            arm.ik(b, -90.0)
        except IKError:
            continue
        return a, b


def _perpendicular(axis: FloatArray, rng: np.random.Generator) -> FloatArray:
    v = rng.normal(size=3)
    v -= (v @ axis) * axis
    out: FloatArray = v / np.linalg.norm(v)
    return out


def _scene(arm: ArmModel, rng: np.random.Generator, crowded: bool) -> Scene:
    while True:
        a, b = _endpoints(arm, rng)
        axis = (b - a) / np.linalg.norm(b - a)
        if crowded:
            k = int(rng.integers(2, 6))
            diameters = rng.uniform(3.0, 7.0, k)
            ts = np.sort(rng.uniform(0.2, 0.8, k))
            # the centre within 0.8 radius of the line: the line is blocked
            offsets = rng.uniform(0.0, 0.8, k) * 0.5 * diameters
        else:
            k = int(rng.integers(6, 11))
            diameters = rng.uniform(5.0, 10.0, k)
            ts = np.sort(rng.uniform(0.1, 0.9, k))
            offsets = rng.uniform(0.0, 10.0, k)
        spheres = [
            Sphere(a + t * (b - a) + off * _perpendicular(axis, rng), 0.5 * d)
            for t, d, off in zip(ts, diameters, offsets, strict=True)
        ]
        if _arm_clear_at(arm, a, spheres) and _arm_clear_at(arm, b, spheres):
            return Scene(a, b, tuple(spheres), planner=PlannerSettings(margin_cm=0.0))


def scenes(seed: int = SCENE_SEED, count: int = CROWDED + SCATTERED) -> list[Scene]:
    """The benchmark's scenes: the first 3/4 crowded, the rest scattered (issue 9's family)."""
    arm = ArmModel()
    rng = np.random.default_rng(seed)
    crowded = round(count * CROWDED / (CROWDED + SCATTERED))
    return [_scene(arm, rng, i < crowded) for i in range(count)]
