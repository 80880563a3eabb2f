"""The joint-space search that gives the whole arm's sampled stage a start free for every
link: its paths are free at a finer check than its own, deterministic, shortcut without
growing, and it gives up within its sample budget when there is no way."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from drivers.labvolt5250.model import ArmModel
from planner import arm_path, joint_path
from planner.joint_path import SearchSettings

LOW, HIGH = np.full(4, -100.0), np.full(4, 100.0)
START, GOAL = np.array([-80.0, 0.0, 0.0, 0.0]), np.array([80.0, 0.0, 0.0, 0.0])
SETTINGS = SearchSettings()


def _wall(u: NDArray[np.float64], slack: float = 0.0) -> NDArray[np.bool_]:
    """A wall at base = 0 (|base| < 10) with one opening: shoulder and elbow above 50 (the
    wall thinner and the opening wider by `slack`)."""
    wall = np.abs(u[:, 0]) < 10.0 - slack
    hole = (u[:, 1] > 50.0 - slack) & (u[:, 2] > 50.0 - slack)
    out: NDArray[np.bool_] = ~wall | hole
    return out


def _never(u: NDArray[np.float64]) -> NDArray[np.bool_]:
    out: NDArray[np.bool_] = np.abs(u[:, 0]) >= 10.0  # a wall with no opening
    return out


def _length(path: NDArray[np.float64]) -> float:
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


def _search(free, seed: int = 0, settings: SearchSettings = SETTINGS):  # type: ignore[no-untyped-def]
    return joint_path.connect(
        START, GOAL, LOW, HIGH, free, np.random.default_rng(seed), settings, lambda: None
    )


def test_the_path_goes_through_the_opening_and_is_free_between_its_checks() -> None:
    path = _search(_wall)
    assert path is not None
    assert np.array_equal(path[0], START) and np.array_equal(path[-1], GOAL)
    # every state of a motion is within check_deg (per joint) of a checked one
    fine = joint_path.densify(path, 0.05)
    assert _wall(fine, SETTINGS.check_deg).all()
    crossing = fine[np.abs(fine[:, 0]) < 10.0 - SETTINGS.check_deg]
    assert crossing.size and (crossing[:, 1:3] > 50.0 - SETTINGS.check_deg).all()
    assert ((path >= LOW) & (path <= HIGH)).all()


def test_the_same_generator_seed_gives_the_same_path() -> None:
    a, b = _search(_wall, 3), _search(_wall, 3)
    assert a is not None and b is not None and np.array_equal(a, b)


def test_shortcuts_never_lengthen_and_keep_the_path_free() -> None:
    raw = _search(_wall, settings=SearchSettings(shortcuts=0))
    assert raw is not None
    cut = joint_path.shortcut(
        raw, _wall, np.random.default_rng(0), SearchSettings(shortcuts=200), lambda: None
    )
    assert _length(cut) <= _length(raw) + 1e-9
    assert np.array_equal(cut[0], raw[0]) and np.array_equal(cut[-1], raw[-1])
    assert _wall(joint_path.densify(cut, 0.05), SETTINGS.check_deg).all()


def test_a_free_straight_motion_is_the_answer() -> None:
    path = _search(lambda u: np.ones(u.shape[0], dtype=bool))
    assert path is not None and np.array_equal(path, np.array([START, GOAL]))


def test_no_way_gives_none_within_the_sample_budget() -> None:
    calls = [0]

    def counted(u: NDArray[np.float64]) -> NDArray[np.bool_]:
        calls[0] += 1
        return _never(u)

    settings = SearchSettings(iterations=200)
    assert _search(counted, settings=settings) is None
    # each sample: one extension and at most (box diagonal / step) connection steps
    per_sample = 1 + int(np.ceil(np.linalg.norm(HIGH - LOW) / settings.step_deg)) + 1
    assert calls[0] <= 1 + settings.iterations * per_sample


def test_the_deadline_is_checked_while_searching() -> None:
    class Late(Exception):
        pass

    def late() -> None:
        raise Late

    with pytest.raises(Late):
        joint_path.connect(START, GOAL, LOW, HIGH, _never, np.random.default_rng(0), SETTINGS, late)


def test_densify_keeps_the_vertices_and_the_step() -> None:
    path = np.array([[0.0, 0, 0, 0], [10.0, 3, 0, 0], [10.0, 3, -7, 0]])
    dense = joint_path.densify(path, 2.0)
    for v in path:
        assert (np.abs(dense - v).max(axis=1) < 1e-12).any()
    assert np.abs(np.diff(dense, axis=0)).max() <= 2.0 + 1e-12


def test_the_limited_coordinates_are_the_models_limits() -> None:
    arm = ArmModel()
    low, high = arm_path.limit_box_deg(arm)
    lim = arm.limits
    ranges = (lim.base_deg, lim.shoulder_deg, lim.elbow_rel_deg, lim.wrist_pitch_rel_deg)
    assert np.array_equal(low, [r.low for r in ranges])
    assert np.array_equal(high, [r.high for r in ranges])
    q = np.random.default_rng(0).uniform(-150.0, 150.0, (50, 4))
    assert np.allclose(arm_path.absolute(arm_path.limited(q)), q)
    u = arm_path.limited(q)
    inside = ((u >= low) & (u <= high)).all(axis=1)
    assert np.array_equal(inside, arm.limit_excess_deg(q) == 0.0)
