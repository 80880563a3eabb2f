"""The mode machine of DESIGN.md and its safety rules, pure (no clock, no I/O).

    disconnected -> (link up, REMOTE answered) -> unhomed -> home -> homing -> idle
    idle <-> moving (-> stopping -> idle); estop from any mode; fault on link loss,
    protocol errors, following error or a tripped limit.

Rules kept here so that the service cannot forget one:
- motion only from `idle`, and only once the setpoint has been re-synced to the measured
  counts after (re)connecting — never a jump to a stale setpoint;
- e-stop latches until `reset`; a tripped limit or a collision-suspect following error
  also requires homing again (the arm may have lost its position);
- every refusal carries an error code of DESIGN.md and a message for a person.

Each event method returns the Transition it caused (or None) for events and the journal.
"""

from __future__ import annotations

from dataclasses import dataclass

from daemon.schema import ErrorCode, Mode

FAULT_NEEDS_HOME = frozenset({"limit", "following_error"})


@dataclass(frozen=True)
class Refusal:
    code: ErrorCode
    message: str


@dataclass(frozen=True)
class Fault:
    kind: str  # link_down, protocol, controller, limit, following_error, home_failed, ...
    message: str


@dataclass(frozen=True)
class Transition:
    old: Mode
    new: Mode
    reason: str


class Supervisor:
    def __init__(self, keep_home_after_link_loss: bool = True) -> None:
        # the same assumed setting the driver is given (DaemonConfig.controller): whether a
        # lost link leaves the controller's counts, and so the homing, intact
        self.keep_home_after_link_loss = keep_home_after_link_loss
        self.mode: Mode = "disconnected"
        self.homed = False
        self.needs_home = False
        self.synced = False  # setpoint == measured counts since the last (re)connection
        self.link_up = False
        self.estop_latched = False
        self.fault: Fault | None = None

    # ------------------------------------------------------------ queries

    def refuse_motion(self) -> Refusal | None:
        """Why a move/jog/gripper request may not start now (None: it may)."""
        if self.estop_latched:
            return Refusal("estop_active", "emergency stop is latched; send reset first")
        if not self.link_up:
            return Refusal("link_down", "the controller's serial link is down")
        if self.mode == "fault" and self.fault is not None:
            return Refusal("fault", f"fault ({self.fault.kind}): {self.fault.message}; reset")
        if self.needs_home or not self.homed:
            why = "the arm may have lost its position" if self.needs_home else "not homed yet"
            return Refusal("not_homed", f"{why}; send home first")
        if self.mode in ("moving", "stopping", "homing"):
            return Refusal("busy", f"the arm is {self.mode}")
        if not self.synced:
            return Refusal("busy", "re-reading the arm's position after reconnecting")
        if self.mode != "idle":
            return Refusal("busy", f"motion is not allowed in mode {self.mode}")
        return None

    def refuse_replace(self) -> Refusal | None:
        """A move with `replace: true` may also start while moving."""
        if self.mode == "moving" and not self.estop_latched and self.link_up:
            return None
        return self.refuse_motion()

    def refuse_home(self) -> Refusal | None:
        if self.estop_latched:
            return Refusal("estop_active", "emergency stop is latched; send reset first")
        if not self.link_up:
            return Refusal("link_down", "the controller's serial link is down")
        if self.mode in ("moving", "stopping", "homing"):
            return Refusal("busy", f"the arm is {self.mode}")
        if self.mode == "fault" and self.fault is not None and not self._fault_cleared_by_home():
            return Refusal("fault", f"fault ({self.fault.kind}): {self.fault.message}; reset")
        return None

    def refuse_reset(self) -> Refusal | None:
        if not self.link_up:
            return Refusal("link_down", "the controller's serial link is down")
        return None

    # ------------------------------------------------------------ link

    def on_connected(self) -> Transition | None:
        """Link up and REMOTE answered; motion waits for on_synced()."""
        self.link_up = True
        self.synced = False
        if self.mode == "disconnected":
            return self._go("unhomed", "controller answered REMOTE")
        if self.mode == "fault" and self.fault is not None and self.fault.kind == "link_down":
            self.fault = None
            return self._go(self._rest_mode(), "link restored")
        return None

    def on_synced(self) -> None:
        """The setpoint now equals the measured counts."""
        self.synced = True

    def on_link_down(self, message: str) -> Transition | None:
        self.link_up = False
        self.synced = False
        if not self.keep_home_after_link_loss:
            self.homed = False
        if self.mode == "disconnected":
            return None
        if self.mode == "estop":
            return None
        return self._fault(Fault("link_down", message))

    # ------------------------------------------------------------ homing

    def on_home_started(self) -> Transition:
        assert self.refuse_home() is None, "home started against the rules"
        self.fault = None
        return self._go("homing", "home requested")

    def on_home_done(self) -> Transition | None:
        if self.mode != "homing":
            return None
        self.homed = True
        self.needs_home = False
        self.synced = False  # counts were zeroed: re-read before any motion
        return self._go("idle", "homed")

    # ------------------------------------------------------------ motion

    def on_motion_started(self, *, replace: bool = False) -> Transition | None:
        refusal = self.refuse_replace() if replace else self.refuse_motion()
        assert refusal is None, f"motion started against the rules: {refusal}"
        if self.mode == "moving":
            return None
        return self._go("moving", "motion started")

    def on_stop_requested(self) -> Transition | None:
        if self.mode != "moving":
            return None
        return self._go("stopping", "stop requested")

    def on_motion_finished(self) -> Transition | None:
        """The trajectory ended or a stop came to rest."""
        if self.mode not in ("moving", "stopping"):
            return None
        return self._go("idle", "motion finished")

    # ------------------------------------------------------------ estop, faults

    def on_estop(self, source: str) -> Transition | None:
        self.estop_latched = True
        if self.mode == "estop":
            return None
        return self._go("estop", f"emergency stop ({source})")

    def on_fault(self, kind: str, message: str) -> Transition | None:
        return self._fault(Fault(kind, message))

    def on_reset(self) -> Transition | None:
        """Clear a latched e-stop and any fault (the controller answered SET ESTOP 0)."""
        self.estop_latched = False
        if self.fault is not None and self.fault.kind in FAULT_NEEDS_HOME:
            self.needs_home = True
        self.fault = None
        if self.mode in ("estop", "fault"):
            self.synced = False  # position may have moved while latched: re-read it
            return self._go(self._rest_mode(), "reset")
        return None

    # ------------------------------------------------------------ internals

    def _fault(self, fault: Fault) -> Transition | None:
        if fault.kind in FAULT_NEEDS_HOME:
            self.needs_home = True
        if self.mode == "estop":
            return None  # the e-stop dominates; the fault is reported but the mode stays
        self.fault = fault
        if self.mode == "fault":
            return None
        return self._go("fault", f"{fault.kind}: {fault.message}")

    def _fault_cleared_by_home(self) -> bool:
        return self.fault is not None and self.fault.kind in FAULT_NEEDS_HOME | {"home_failed"}

    def _rest_mode(self) -> Mode:
        if not self.link_up:
            return "disconnected"
        return "idle" if self.homed and not self.needs_home else "unhomed"

    def _go(self, new: Mode, reason: str) -> Transition:
        t = Transition(self.mode, new, reason)
        self.mode = new
        return t
