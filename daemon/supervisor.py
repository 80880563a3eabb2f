"""The mode machine of the modes contract (docs/api.md) and its safety rules, pure (no clock,
no I/O).

    disconnected -> (link up, REMOTE answered) -> unhomed -> home -> homing -> idle
    idle <-> moving (-> stopping -> idle); estop from any mode; fault on link loss,
    protocol errors, following error, a tripped limit or a late control loop.

Rules kept here so that the service cannot forget one:
- motion only from `idle`, and only once the setpoint has been re-synced to the measured
  counts after (re)connecting — never a jump to a stale setpoint;
- motion only while the arm is at rest in `idle` (the one motion slot itself, reserved from a
  motion's acceptance to its end, is the control loop's: daemon/loop_core.py);
- e-stop and every fault (a lost link included, after it is back) latch until `reset`; a
  tripped limit or a collision-suspect following error also requires homing again (the arm
  may have lost its position); so does an outage after which the controller's counts do not
  prove that it kept its homing;
- starting HARDHOME ends the old homing: a homing that is stopped leaves the arm unhomed;
- nothing moves while the journal cannot record it: motion and homing are refused
  `journal_unavailable` from the journal's failure until it writes again, its `journal` fault
  latches until `reset`, and `reset` itself waits for the journal (it could not be recorded);
- every refusal carries an error code of the API and a message for a person.

Each event method returns the Transition it caused (or None) for events and the journal.
"""

from __future__ import annotations

from dataclasses import dataclass

from daemon.loop_events import Fault
from daemon.wire.schema import ErrorCode, FaultKind, Mode

FAULT_NEEDS_HOME: frozenset[FaultKind] = frozenset({"limit", "following_error"})


class Refused(Exception):
    """Why a request is not done: one of the API's error codes and words for a person. The
    supervisor returns it (None: allowed); the planner's worker raises it."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(code, message)
        self.code: ErrorCode = code
        self.message = message


@dataclass(frozen=True)
class Transition:
    old: Mode
    new: Mode
    reason: str


class Supervisor:
    def __init__(self) -> None:
        self.mode: Mode = "disconnected"
        self.homed = False
        self.needs_home = False
        self.synced = False  # setpoint == measured counts since the last (re)connection
        self.link_up = False
        self.estop_latched = False
        self.fault: Fault | None = None
        self.homing_step: tuple[int, int | None] = (0, None)  # (done, total) while homing
        self.journal_ok = True  # the journal writes (see on_journal_failed)
        self._journal_why = ""

    # ------------------------------------------------------------ queries

    def refuse_motion(self) -> Refused | None:
        """Why a move/jog/gripper request may not start now (None: it may)."""
        if (refused := self._refuse_arm_command()) is not None:
            return refused
        if self.mode == "fault" and self.fault is not None:
            return _fault_refusal(self.fault)
        if self.mode == "homing":
            done, total = self.homing_step
            of = f" of {total}" if total else ""
            return Refused("busy", f"homing in progress ({done}{of} steps done)")
        if self.needs_home or not self.homed:
            why = "the arm may have lost its position" if self.needs_home else "not homed yet"
            return Refused("not_homed", f"{why}; send home first")
        if self.mode in ("moving", "stopping"):
            return Refused("busy", f"the arm is {self.mode}")
        if not self.synced:
            return Refused("busy", "re-reading the arm's position after reconnecting")
        if self.mode != "idle":
            return Refused("busy", f"motion is not allowed in mode {self.mode}")
        return None

    def refuse_replace(self) -> Refused | None:
        """A move with `replace: true` may also be accepted while moving."""
        if not self.journal_ok:
            return self._journal_refusal()
        if self.mode == "moving" and not self.estop_latched and self.link_up:
            return None
        return self.refuse_motion()

    def refuse_home(self) -> Refused | None:
        if (refused := self._refuse_arm_command()) is not None:
            return refused
        if self.mode in ("moving", "stopping", "homing"):
            return Refused("busy", f"the arm is {self.mode}")
        if self.mode == "fault" and self.fault is not None and not self._fault_cleared_by_home():
            return _fault_refusal(self.fault)
        return None

    def refuse_reset(self) -> Refused | None:
        if not self.journal_ok:  # what it clears could not be recorded: the latch stays
            return self._journal_refusal()
        if not self.link_up:
            return Refused("link_down", "the controller's serial link is down")
        if self.mode in ("moving", "stopping"):
            return Refused("busy", f"the arm is {self.mode}: nothing to reset")
        return None

    def needs_reset(self) -> bool:
        """Whether a reset has anything to clear (else it is answered without a command)."""
        return self.estop_latched or self.mode in ("estop", "fault")

    def refuse_scene_change(self) -> Refused | None:
        """The scene changes only while no motion is reserved, planned or running."""
        if self.mode in ("moving", "stopping"):
            return Refused("busy", f"the arm is {self.mode}: the scene changes only while idle")
        return None

    # ------------------------------------------------------------ link

    def on_connected(self, homing_kept: bool) -> Transition | None:
        """Link up and REMOTE answered; motion waits for on_synced()."""
        self.link_up = True
        self.synced = False
        if not homing_kept:
            self.homed = False
        if self.mode == "disconnected":
            return self._go(self._rest_mode(), "controller answered REMOTE")
        # a link_down fault stays until `reset`, like every fault (docs/api.md): a motion it
        # cut short, or the controller's power cycle, is acknowledged before anything moves
        return None

    def on_synced(self) -> None:
        """The setpoint now equals the measured counts."""
        self.synced = True

    def on_link_down(self, message: str) -> Transition | None:
        self.link_up = False
        self.synced = False
        if self.mode in ("disconnected", "estop"):
            return None
        if self.mode == "homing":
            self.homed = False
        return self._fault(Fault("link_down", message))

    # ------------------------------------------------------------ homing

    def on_home_started(self) -> Transition:
        assert self.refuse_home() is None, "home started against the rules"
        self.fault = None
        self.homed = False  # HARDHOME re-zeroes the axes: the old homing is gone from here on
        self.homing_step = (0, None)
        return self._go("homing", "home requested")

    def on_home_progress(self, done: int, total: int | None) -> None:
        self.homing_step = (done, total)

    def on_home_done(self) -> Transition | None:
        if self.mode != "homing":
            return None
        self.homed = True
        self.needs_home = False
        self.synced = False  # counts were zeroed: re-read before any motion
        return self._go("idle", "homed")

    def on_home_ended(self, message: str) -> Transition | None:
        """HARDHOME ended without homing (stopped or failed): unhomed, or the e-stop stays."""
        self.homed = False
        if self.mode != "homing":
            return None
        return self._go("unhomed", message)

    # ------------------------------------------------------------ motion

    def on_motion_started(self) -> Transition | None:
        """The first RUN of a motion has left."""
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
        if self.mode == "homing":
            self.homed = False
        if self.mode == "estop":
            return None
        return self._go("estop", f"emergency stop ({source})")

    def on_fault(self, kind: FaultKind, message: str) -> Transition | None:
        return self._fault(Fault(kind, message))

    def on_journal_failed(self, reason: str) -> Transition | None:
        """The journal cannot write: nothing may move until it can; a `journal` fault."""
        self.journal_ok, self._journal_why = False, reason
        return self._fault(Fault("journal", reason))

    def on_journal_recovered(self) -> None:
        """The journal writes again; its fault stays latched until `reset`."""
        self.journal_ok, self._journal_why = True, ""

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

    def _refuse_arm_command(self) -> Refused | None:
        """What refuses every command that moves the arm, first: no journal to record it, the
        e-stop latched, no link to send it on."""
        if not self.journal_ok:
            return self._journal_refusal()
        if self.estop_latched:
            return Refused("estop_active", "emergency stop is latched; send reset first")
        if not self.link_up:
            return Refused("link_down", "the controller's serial link is down")
        return None

    def _journal_refusal(self) -> Refused:
        return Refused(
            "journal_unavailable",
            f"the journal cannot be written ({self._journal_why}): nothing moves until it can",
        )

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


def _fault_refusal(fault: Fault) -> Refused:
    return Refused("fault", f"fault ({fault.kind}): {fault.message}; reset")
