"""The Lab-Volt 5250 arm: geometry, kinematics, joint limits and encoder calibration.

Pure: no I/O, no clock. Every number is a setting whose default is the calibrated arm of
docs/protocol.md (elemprod/lv5250); other arms differ by a few per cent, so owners
override them in the daemon's config. Units are centimetres and degrees throughout, because
the paper's scenes are in centimetres; the controller's own unit, the encoder count, appears
only in the calibration (`to_counts` / `from_counts`).

Shoulder, elbow and wrist-pitch angles are *absolute* (from the horizontal plane), as the
arm's belt drives make them; the mechanical limits of the elbow and the wrist are *relative*
(to the upper arm and to the forearm), so both kinds of limit are checked.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

# re-exported: the model is where most code looks for them
from drivers.labvolt5250.joints import AXES as AXES
from drivers.labvolt5250.joints import JOINTS as JOINTS
from drivers.labvolt5250.joints import TOOL_JOINTS as TOOL_JOINTS

# how this model fails: the planner's own words (planner/arm.py), re-exported for drivers
from planner.arm import IKError as IKError
from planner.arm import JointLimitViolation as JointLimitViolation
from planner.arm import Unreachable as Unreachable

if TYPE_CHECKING:
    from planner.arm import Pose

FloatArray = NDArray[np.float64]


Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class _Settings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Range(_Settings):
    """A closed interval; `low <= high` is checked so a swapped pair fails loudly."""

    low: Finite
    high: Finite

    @model_validator(mode="after")
    def _ordered(self) -> Range:
        if self.low > self.high:
            raise ValueError(f"low ({self.low}) is above high ({self.high})")
        return self

    def contains(self, value: float) -> bool:
        return self.low <= value <= self.high


class Geometry(_Settings):
    """Link lengths of one measured arm (docs/protocol.md). Likely, not sure."""

    shoulder_height_cm: Positive = 38.4
    upper_arm_cm: Positive = 36.04
    forearm_cm: Positive = 22.85
    tool_cm: Positive = 16.54  # wrist-pitch axis to the tool point
    radial_offset_cm: Finite = 0.3


class LinkRadii(_Settings):
    """Capsule radii for whole-arm collision checks. Assumed: nobody has published them."""

    upper_arm_cm: NonNegative = 3.0
    forearm_cm: NonNegative = 2.5
    gripper_cm: NonNegative = 2.0


class AxisCalibration(_Settings):
    """counts = counts_per_unit * (value - value_at_zero); degrees, or mm for the gripper."""

    counts_per_unit: Annotated[float, Field(allow_inf_nan=False)]
    value_at_zero: Finite = 0.0

    @model_validator(mode="after")
    def _nonzero(self) -> AxisCalibration:
        if self.counts_per_unit == 0:
            raise ValueError("counts_per_unit must not be zero")
        return self

    def to_counts(self, value: float) -> int:
        return round(self.counts_per_unit * (value - self.value_at_zero))

    def to_value(self, counts: int) -> float:
        return counts / self.counts_per_unit + self.value_at_zero

    @property
    def resolution(self) -> float:
        """What one count measures (degrees, or mm for the gripper)."""
        return 1.0 / abs(self.counts_per_unit)

    def to_counts_inside(
        self, value: float, inside: Callable[[float], bool], value_inside: bool | None = None
    ) -> int:
        """The count nearest `value`, unless that count's value is beyond a limit that
        `value` itself is within (`inside(v)`: v within the limit; `value_inside`: whether
        `value` is, when that is judged otherwise): then the nearest count within it.

        A limit lies between two counts, so the count nearest a value at the limit can be
        beyond it (105.69 mm is 114990.72 counts; 114991 reads 105.690257 mm): a target
        rounded so would leave the arm where its measured pose breaks the limit. A value
        beyond its limit keeps its nearest count, for the limit check to refuse.
        """
        n = self.to_counts(value)
        if inside(self.to_value(n)) or not (
            inside(value) if value_inside is None else value_inside
        ):
            return n
        # a relative limit's parent was rounded too, by up to a count and a half of its own
        for step in (1, 2, 3):
            for c in sorted((n - step, n + step), key=lambda c: abs(self.to_value(c) - value)):
                if inside(self.to_value(c)):
                    return c
        return n


class Calibration(_Settings):
    """Encoder calibration of one arm (elemprod/lv5250); the other public arm differs by ~1 %."""

    gripper: AxisCalibration = AxisCalibration(counts_per_unit=1088.0)
    wrist_roll: AxisCalibration = AxisCalibration(counts_per_unit=526.3)
    wrist_pitch: AxisCalibration = AxisCalibration(counts_per_unit=-567.54)
    elbow: AxisCalibration = AxisCalibration(counts_per_unit=-659.785)
    shoulder: AxisCalibration = AxisCalibration(counts_per_unit=659.785, value_at_zero=108.0)
    base: AxisCalibration = AxisCalibration(counts_per_unit=659.785)

    def axis(self, name: str) -> AxisCalibration:
        cal: AxisCalibration = getattr(self, name)
        return cal


class JointLimits(_Settings):
    """Mechanical limits, valid only after HARDHOME. Elbow and wrist pitch are relative."""

    base_deg: Range = Range(low=-155.0, high=155.0)
    shoulder_deg: Range = Range(low=-30.0, high=120.0)
    elbow_rel_deg: Range = Range(low=-125.0, high=125.0)  # elbow - shoulder
    wrist_pitch_rel_deg: Range = Range(low=-60.0, high=85.0)  # wrist_pitch - elbow
    # Assumed: the roll axis turns without a limit; one turn each way keeps counts bounded.
    wrist_roll_deg: Range = Range(low=-360.0, high=360.0)
    # 0 .. 115000 counts at 1088 counts/mm; driven past open the worm drive can jam.
    gripper_mm: Range = Range(low=0.0, high=105.69)


@dataclass(frozen=True, slots=True)
class JointPosition:
    """A full arm pose: degrees (absolute for shoulder, elbow, wrist pitch) and gripper mm."""

    base: float
    shoulder: float
    elbow: float
    wrist_pitch: float
    wrist_roll: float = 0.0
    gripper_mm: float = 0.0

    def as_array(self) -> FloatArray:
        """The four joints that move the tool point: [base, shoulder, elbow, wrist_pitch]."""
        return np.array([self.base, self.shoulder, self.elbow, self.wrist_pitch], dtype=float)

    @classmethod
    def from_array(
        cls, q: ArrayLike, wrist_roll: float = 0.0, gripper_mm: float = 0.0
    ) -> JointPosition:
        b, s, e, w = (float(v) for v in np.asarray(q, dtype=float).reshape(4))
        return cls(b, s, e, w, wrist_roll, gripper_mm)

    def as_dict(self) -> dict[str, float]:
        return {name: float(getattr(self, name)) for name in JOINTS}


# IK of a pose exactly at a limit comes back slightly beyond it: 1e-13 deg usually, up to a
# few 1e-9 deg near full stretch (arccos near 1 keeps half the digits: hypothesis found
# 3.1e-9 deg at an elbow bent 0.0005 deg). That much is rounding (1e-6 deg: 0.0007 counts).
_LIMIT_ROUNDING_DEG = 1e-6

# Names of the checked quantities, the columns of `_limit_values`.
_LIMIT_NAMES = ("base", "shoulder", "elbow relative to shoulder", "wrist_pitch relative to elbow")

# A *measured* pose is judged as a motion's start with this many counts of each axis a limit
# involves as tolerance (`ArmModel.measured_start`): the counts are all the daemon knows of
# where the arm is, and a limit lies between two counts, so an arm at its limit can read up
# to a count beyond it (a controller that settles on the other count, an arm left there by a
# version that rounded to the nearest count). Refusing it would leave the arm unable to move
# away from where it was sent; one count is the resolution, nothing more is forgiven.
MEASURED_LIMIT_TOLERANCE_COUNTS = 1


class ArmModel(_Settings):
    """Everything the planner, driver and fake robot need to know about one arm."""

    geometry: Geometry = Geometry()
    radii: LinkRadii = LinkRadii()
    calibration: Calibration = Calibration()
    limits: JointLimits = JointLimits()
    table_z_cm: Finite = 0.0  # the table plane the base stands on

    # ---- kinematics -------------------------------------------------------------------

    def fk(self, j: Pose) -> FloatArray:
        """Tool point (cm) of a pose; the wrist roll does not move it."""
        return np.asarray(self.fk_array(j.as_array()[None, :])[0], dtype=float)

    def fk_array(self, q: ArrayLike) -> FloatArray:
        """Tool points (N,3) of poses q (N,4) = [base, shoulder, elbow, wrist_pitch] degrees."""
        return self.link_points(q)[:, 3, :]

    def link_points(self, q: ArrayLike) -> FloatArray:
        """(N,4,3): shoulder joint, elbow, wrist-pitch joint and tool point of each pose.

        Consecutive points bound the upper-arm, forearm and gripper capsules.
        """
        qa = np.radians(np.asarray(q, dtype=float).reshape(-1, 4))
        g = self.geometry
        b, s, e, w = qa[:, 0], qa[:, 1], qa[:, 2], qa[:, 3]
        cb, sb = np.cos(b), np.sin(b)
        r = np.zeros((qa.shape[0], 4))
        z = np.full((qa.shape[0], 4), g.shoulder_height_cm)
        r[:, 1] = g.upper_arm_cm * np.cos(s)
        z[:, 1] += g.upper_arm_cm * np.sin(s)
        r[:, 2] = r[:, 1] + g.forearm_cm * np.cos(e)
        z[:, 2] = z[:, 1] + g.forearm_cm * np.sin(e)
        r[:, 3] = r[:, 2] + g.tool_cm * np.cos(w) + g.radial_offset_cm
        z[:, 3] = z[:, 2] + g.tool_cm * np.sin(w)
        out = np.empty((qa.shape[0], 4, 3))
        out[:, :, 0] = r * cb[:, None]
        out[:, :, 1] = r * sb[:, None]
        out[:, :, 2] = z
        return out

    def ik_array(
        self, xyz: ArrayLike, pitch_deg: ArrayLike, elbow_up: bool = True, over_top: bool = False
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Closed-form IK of N targets at given tool pitches, one branch.

        `elbow_up` picks the two-link branch; `over_top` turns the base half a revolution so
        the arm reaches the target leaning back over its own base. Returns q (N,4), in the
        representation whose relative angles lie in (-180, 180] (the only one that can be in
        the limits, since counts are linear in the absolute angles), and a reachability mask.
        Limits are *not* applied here (use `limit_excess_deg`), so that optimisers get a
        continuous measure of how far off they are; unreachable rows hold a finite pose. A
        pose within IK's rounding of a limit (`_LIMIT_ROUNDING_DEG`) is put onto it: the
        rounding must not make a goal exactly at a limit read beyond it, and so unplannable.
        """
        p = np.asarray(xyz, dtype=float).reshape(-1, 3)
        w = np.radians(np.broadcast_to(np.asarray(pitch_deg, dtype=float), (p.shape[0],)))
        g = self.geometry
        base = np.arctan2(p[:, 1], p[:, 0])
        r = np.hypot(p[:, 0], p[:, 1])
        if over_top:
            base = base + np.pi
            r = -r
        rw = r - g.radial_offset_cm - g.tool_cm * np.cos(w)
        zw = p[:, 2] - g.shoulder_height_cm - g.tool_cm * np.sin(w)
        l1, l2 = g.upper_arm_cm, g.forearm_cm
        d2 = rw * rw + zw * zw
        d = np.sqrt(d2)
        cos_a = (l1 * l1 + d2 - l2 * l2) / (2.0 * l1 * np.maximum(d, 1e-12))
        reachable = (d <= l1 + l2 + 1e-9) & (d >= abs(l1 - l2) - 1e-9)
        alpha = np.arccos(np.clip(cos_a, -1.0, 1.0))
        phi = np.arctan2(zw, rw)
        s = phi + alpha if elbow_up else phi - alpha
        e = np.arctan2(zw - l1 * np.sin(s), rw - l1 * np.cos(s))
        q = _canonical(np.degrees(np.stack([base, s, e, w], axis=1)))
        excess = self.limit_excess_deg(q)
        for k in np.flatnonzero((excess > 0) & (excess <= _LIMIT_ROUNDING_DEG)):
            q[k] = self._clip_to_limits(q[k])
        return q, reachable

    def ik(
        self,
        xyz_cm: ArrayLike,
        pitch_deg: float,
        wrist_roll: float = 0.0,
        gripper_mm: float = 0.0,
    ) -> list[JointPosition]:
        """Every pose within the limits that puts the tool point at xyz_cm with that pitch.

        Raises `Unreachable` if the point is out of reach, or `JointLimitViolation` naming the
        limit that the nearest-to-valid solution breaks. Solutions come elbow-up first.
        """
        p = np.asarray(xyz_cm, dtype=float).reshape(3)
        if not (np.all(np.isfinite(p)) and math.isfinite(pitch_deg)):
            raise Unreachable(f"target {p.tolist()} / pitch {pitch_deg} is not finite")
        candidates: list[FloatArray] = []
        for over_top in (False, True):
            for elbow_up in (True, False):
                q, ok = self.ik_array(p[None, :], np.array([pitch_deg]), elbow_up, over_top)
                if ok[0]:
                    candidates.append(q[0])
        if not candidates:
            reason = f"with the tool pitched at {pitch_deg:g} deg: {self._reach_gap(p, pitch_deg)}"
            raise Unreachable(
                f"({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) cm is out of the arm's reach {reason}",
                reason,
            )
        solutions: list[JointPosition] = []
        seen: list[FloatArray] = []
        for q in candidates:
            if self.limit_excess_deg(q[None, :])[0] > _LIMIT_ROUNDING_DEG:
                continue
            q = self._clip_to_limits(q)  # a pose at a limit must not read 1e-13 beyond it
            if any(np.allclose(q, other, atol=1e-9) for other in seen):
                continue
            seen.append(q)
            solutions.append(JointPosition.from_array(q, wrist_roll, gripper_mm))
        if not solutions:
            worst = min(candidates, key=lambda q: float(self.limit_excess_deg(q[None, :])[0]))
            self._raise_worst_limit(worst, detail=f"reaching {p.round(3).tolist()} cm")
        for sol in solutions:
            self.check_limits(sol)
        return solutions

    def _reach_gap(self, p: FloatArray, pitch_deg: float) -> str:
        """How far the wrist would be from where the upper arm and forearm can put it."""
        g = self.geometry
        w = math.radians(pitch_deg)
        r = math.hypot(p[0], p[1]) - g.radial_offset_cm - g.tool_cm * math.cos(w)
        d = math.hypot(r, p[2] - g.shoulder_height_cm - g.tool_cm * math.sin(w))
        far, near = g.upper_arm_cm + g.forearm_cm, abs(g.upper_arm_cm - g.forearm_cm)
        if d > far:
            return (
                f"its wrist would be {d:.1f} cm from the shoulder axis, {d - far:.1f} cm beyond "
                f"the {far:.1f} cm the upper arm and forearm reach"
            )
        return (
            f"its wrist would be {d:.1f} cm from the shoulder axis, {near - d:.1f} cm closer "
            f"than the {near:.1f} cm the upper arm and forearm fold to"
        )

    # ---- limits -----------------------------------------------------------------------

    def _limit_values(self, q: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        lim = self.limits
        values = np.stack([q[:, 0], q[:, 1], q[:, 2] - q[:, 1], q[:, 3] - q[:, 2]], axis=1)
        ranges = (lim.base_deg, lim.shoulder_deg, lim.elbow_rel_deg, lim.wrist_pitch_rel_deg)
        low = np.array([r.low for r in ranges])
        high = np.array([r.high for r in ranges])
        return values, low, high

    def _clip_to_limits(self, q: FloatArray) -> FloatArray:
        lim = self.limits
        out = np.array(q, dtype=float)
        out[0] = np.clip(out[0], lim.base_deg.low, lim.base_deg.high)
        out[1] = np.clip(out[1], lim.shoulder_deg.low, lim.shoulder_deg.high)
        out[2] = _relative_within(out[1], out[2], lim.elbow_rel_deg)
        out[3] = _relative_within(out[2], out[3], lim.wrist_pitch_rel_deg)
        return out

    def limit_margins_deg(self, q: ArrayLike) -> FloatArray:
        """Signed degrees inside each joint limit per pose (N, 8), < 0 outside: the lower
        bound, then the upper, of base, shoulder, elbow - shoulder and wrist_pitch - elbow.
        The one computation of the limits that moving the tool point involves: the planner
        takes its slopes from it, `limit_excess_deg` and `check_limits` their verdicts."""
        qa = np.asarray(q, dtype=float).reshape(-1, 4)
        values, low, high = self._limit_values(qa)
        return np.concatenate([values - low, high - values], axis=1)

    def limit_excess_deg(self, q: ArrayLike) -> FloatArray:
        """How far (degrees) each pose's worst limit is exceeded; 0 when all hold."""
        worst = np.min(self.limit_margins_deg(q), axis=1)
        return np.asarray(np.maximum(-worst, 0.0), dtype=float)

    def raise_for_limits(self, q: ArrayLike, detail: str = "") -> None:
        """Raise `JointLimitViolation` naming the worst limit pose q (4,) breaks, if any."""
        qa = np.asarray(q, dtype=float).reshape(4)
        if self.limit_excess_deg(qa[None, :])[0] > 0:
            self._raise_worst_limit(qa, detail)

    def _raise_worst_limit(self, q: FloatArray, detail: str = "") -> None:
        values, low, high = self._limit_values(q.reshape(1, 4))
        k = int(np.argmin(self.limit_margins_deg(q)[0])) % 4
        raise JointLimitViolation(_LIMIT_NAMES[k], float(values[0, k]), low[k], high[k], detail)

    def check_limits(self, j: Pose) -> None:
        """Raise `JointLimitViolation` naming the first limit the pose breaks."""
        values = (j.base, j.shoulder, j.elbow, j.wrist_pitch, j.wrist_roll, j.gripper_mm)
        if not all(math.isfinite(v) for v in values):
            raise JointLimitViolation("pose", math.nan, -math.inf, math.inf, "not finite")
        q = j.as_array()
        if self.limit_excess_deg(q[None, :])[0] > 0:
            self._raise_worst_limit(q)
        lim = self.limits
        if not lim.wrist_roll_deg.contains(j.wrist_roll):
            raise JointLimitViolation(
                "wrist_roll", j.wrist_roll, lim.wrist_roll_deg.low, lim.wrist_roll_deg.high
            )
        if not lim.gripper_mm.contains(j.gripper_mm):
            raise JointLimitViolation(
                "gripper_mm", j.gripper_mm, lim.gripper_mm.low, lim.gripper_mm.high
            )

    def measured_tolerances(self) -> dict[str, float]:
        """How far beyond each limit a measured pose may read and still start a motion
        (`MEASURED_LIMIT_TOLERANCE_COUNTS` counts of each axis the limit involves: both
        axes of a relative limit), in the limit's unit, by the names limits are reported by."""
        res = {name: self.calibration.axis(name).resolution for name in AXES}
        n = MEASURED_LIMIT_TOLERANCE_COUNTS
        return {
            "base": n * res["base"],
            "shoulder": n * res["shoulder"],
            "elbow relative to shoulder": n * (res["elbow"] + res["shoulder"]),
            "wrist_pitch relative to elbow": n * (res["wrist_pitch"] + res["elbow"]),
            "wrist_roll": n * res["wrist_roll"],
            "gripper_mm": n * res["gripper"],
        }

    def measured_start(self, j: JointPosition) -> JointPosition:
        """A measured pose as the start of a motion: itself when it is within its limits;
        brought onto the limits it reads beyond by no more than `measured_tolerances` (the
        resolution of its counts), so that the motion starts within them; otherwise
        `JointLimitViolation` naming the limit and the tolerance it exceeds."""
        try:
            self.check_limits(j)
            return j
        except JointLimitViolation as exc:
            if exc.joint == "pose":  # not finite: nothing to forgive
                raise
        tol = self.measured_tolerances()
        q = j.as_array()
        values, low, high = self._limit_values(q[None, :])
        lim = self.limits
        checked = [
            *(
                (_LIMIT_NAMES[k], float(values[0, k]), float(low[k]), float(high[k]))
                for k in range(4)
            ),
            ("wrist_roll", j.wrist_roll, lim.wrist_roll_deg.low, lim.wrist_roll_deg.high),
            ("gripper_mm", j.gripper_mm, lim.gripper_mm.low, lim.gripper_mm.high),
        ]
        for name, value, lo, hi in checked:
            if value < lo - tol[name] or value > hi + tol[name]:
                unit = "mm" if name == "gripper_mm" else "deg"
                raise JointLimitViolation(
                    name, value, lo, hi, f"more than the {tol[name]:.2g} {unit} one count measures"
                )
        return JointPosition.from_array(
            self._clip_to_limits(q),
            float(np.clip(j.wrist_roll, lim.wrist_roll_deg.low, lim.wrist_roll_deg.high)),
            float(np.clip(j.gripper_mm, lim.gripper_mm.low, lim.gripper_mm.high)),
        )

    # ---- calibration ------------------------------------------------------------------

    def to_counts(self, j: JointPosition) -> tuple[int, int, int, int, int, int]:
        """Encoder counts in controller order (gripper, roll, pitch, elbow, shoulder, base).

        Each axis's count is the nearest, rounded toward the inside where the nearest would
        be beyond a limit the pose is within (`AxisCalibration.to_counts_inside`), the
        relative limits judged against the parent's count: a pose within its limits always
        becomes counts whose pose (`from_counts`) is within them too.
        """
        cal, lim = self.calibration, self.limits
        base = cal.base.to_counts_inside(j.base, lim.base_deg.contains)
        shoulder = cal.shoulder.to_counts_inside(j.shoulder, lim.shoulder_deg.contains)
        s_at = cal.shoulder.to_value(shoulder)
        elbow = cal.elbow.to_counts_inside(
            j.elbow,
            lambda v: lim.elbow_rel_deg.contains(v - s_at),
            lim.elbow_rel_deg.contains(j.elbow - j.shoulder),
        )
        e_at = cal.elbow.to_value(elbow)
        pitch = cal.wrist_pitch.to_counts_inside(
            j.wrist_pitch,
            lambda v: lim.wrist_pitch_rel_deg.contains(v - e_at),
            lim.wrist_pitch_rel_deg.contains(j.wrist_pitch - j.elbow),
        )
        return (
            cal.gripper.to_counts_inside(j.gripper_mm, lim.gripper_mm.contains),
            cal.wrist_roll.to_counts_inside(j.wrist_roll, lim.wrist_roll_deg.contains),
            pitch,
            elbow,
            shoulder,
            base,
        )

    def on_counts(self, j: JointPosition) -> JointPosition:
        """The pose the counts of `j` stand for: where a commanded `j` really lands."""
        return self.from_counts(self.to_counts(j))

    def from_counts(self, counts: Sequence[int]) -> JointPosition:
        """The pose that six encoder counts (controller order) stand for."""
        if len(counts) != len(AXES):
            raise ValueError(f"expected {len(AXES)} counts, got {len(counts)}")
        cal = self.calibration
        g, wr, wp, el, sh, ba = (int(c) for c in counts)
        return JointPosition(
            base=cal.base.to_value(ba),
            shoulder=cal.shoulder.to_value(sh),
            elbow=cal.elbow.to_value(el),
            wrist_pitch=cal.wrist_pitch.to_value(wp),
            wrist_roll=cal.wrist_roll.to_value(wr),
            gripper_mm=cal.gripper.to_value(g),
        )

    def absolute_ranges_deg(self) -> dict[str, Range]:
        """The widest range of each axis's own value that the limits allow.

        Elbow and wrist pitch are limited relative to their parent, so their absolute ranges
        are the parent's range widened by the relative one; what the switches can enforce.
        """
        lim = self.limits
        sh, el_rel, wp_rel = lim.shoulder_deg, lim.elbow_rel_deg, lim.wrist_pitch_rel_deg
        elbow = Range(low=sh.low + el_rel.low, high=sh.high + el_rel.high)
        pitch = Range(low=elbow.low + wp_rel.low, high=elbow.high + wp_rel.high)
        return {
            "gripper": lim.gripper_mm,
            "wrist_roll": lim.wrist_roll_deg,
            "wrist_pitch": pitch,
            "elbow": elbow,
            "shoulder": sh,
            "base": lim.base_deg,
        }

    def count_ranges(self) -> tuple[tuple[int, int], ...]:
        """Per-axis (low, high) counts the limits allow, in controller order."""
        ranges = self.absolute_ranges_deg()
        out: list[tuple[int, int]] = []
        for name in AXES:
            cal, r = self.calibration.axis(name), ranges[name]
            a, b = cal.to_counts_inside(r.low, r.contains), cal.to_counts_inside(r.high, r.contains)
            out.append((min(a, b), max(a, b)))
        return tuple(out)

    def home(self) -> JointPosition:
        """The pose at all-zero counts: where HARDHOME leaves the arm."""
        return self.from_counts((0, 0, 0, 0, 0, 0))


def _wrap(angle_deg: FloatArray) -> FloatArray:
    return np.asarray(180.0 - (180.0 - angle_deg) % 360.0, dtype=float)


def _canonical(q: FloatArray) -> FloatArray:
    """Base and shoulder in (-180, 180], elbow and wrist pitch within 180 of their parent."""
    out = np.empty_like(q)
    out[:, 0] = _wrap(q[:, 0])
    out[:, 1] = _wrap(q[:, 1])
    out[:, 2] = out[:, 1] + _wrap(q[:, 2] - out[:, 1])
    out[:, 3] = out[:, 2] + _wrap(q[:, 3] - out[:, 2])
    return out


def _relative_within(base: float, value: float, limits: Range) -> float:
    """`value` moved (if needed) so that `value - base` lies within the limits exactly: base +
    a clipped difference can round one ulp beyond the limit (hypothesis found 85 + 1e-14)."""
    v = float(base + np.clip(value - base, limits.low, limits.high))
    while v - base > limits.high:
        v = math.nextafter(v, -math.inf)
    while v - base < limits.low:
        v = math.nextafter(v, math.inf)
    return v
