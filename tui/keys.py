"""The operator's keys, defined once: the app's bindings (so its footer) and its command
palette come from KEYS, the lab view's from LAB_KEYS, and a test holds the README's key
tables to them."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from textual.binding import Binding, BindingType

JOG_STEP_DEG = 2.0  # what one press of a jog key moves the selected joint


@dataclass(frozen=True)
class Key:
    """One action and the keys bound to it."""

    keys: tuple[str, ...]  # Textual's key names; the first is the one the footer shows
    action: str  # the app's action, in Textual's syntax: "jog(1)"
    label: str  # the footer's word
    description: str  # the README's words (consecutive keys with the same words: one row)
    palette: tuple[str, str] | None  # the palette's command and help; None: Textual's own
    key_display: str | None = None  # how the footer shows the key; None: Textual's way
    shown: bool = True  # in the footer
    priority: bool = False  # before any screen, dialog or focused input sees it


KEYS: tuple[Key, ...] = (
    Key(("space", "e"), "estop", "E-STOP",
        "e-stop, on every screen and in every dialog: caught before any widget, a focused "
        "text field included",
        ("E-stop", "Emergency stop (space or e, anywhere)"), "space/e", priority=True),
    Key(("h",), "home", "Home", "home (HARDHOME)", ("Home", "HARDHOME the arm (h)")),
    Key(("p",), "plan", "Plan", "plan the task's next leg (shows the plan, moves nothing)",
        ("Plan", "Plan the task's next leg (p)")),
    Key(("enter",), "execute", "Run",
        "run the task: to its start if the arm is elsewhere, then start → goal",
        ("Run", "Run the task: to its start, then to its goal (enter)")),
    Key(("s",), "stop", "Stop", "controlled stop",
        ("Stop", "Controlled stop of the motion or homing (s)")),
    Key(("r",), "reset", "Reset", "reset a latched e-stop or a fault",
        ("Reset", "Clear a latched e-stop or a fault (r)")),
    Key(("g",), "gripper", "Grip", "open / close the gripper",
        ("Gripper", "Open or close the gripper (g)")),
    Key(("up",), "select_joint(-1)", "Joint", "select the joint to jog",
        ("Previous joint", "Select the previous joint to jog (up)"), "↑↓"),
    Key(("down",), "select_joint(1)", "Joint", "select the joint to jog",
        ("Next joint", "Select the next joint to jog (down)"), shown=False),
    Key(("left", "left_square_bracket"), "jog(-1)", "Jog",
        f"jog the selected joint by {JOG_STEP_DEG:g}°",
        ("Jog -", "Jog the selected joint down ([ or left)"), "←→[ ]"),
    Key(("right", "right_square_bracket"), "jog(1)", "Jog+",
        f"jog the selected joint by {JOG_STEP_DEG:g}°",
        ("Jog +", "Jog the selected joint up (] or right)"), shown=False),
    Key(("t",), "teach", "Teach", "teach the arm's pose as it is now under a name you type "
        "(a move or a task can then go there)",
        ("Teach", "Store the arm's pose under a name (t)"),
        shown=False),  # not in the footer: it is full at 80 columns
    Key(("o",), "scene", "Scene",
        "the scene: a file from the list, or start, goal and obstacles edited in a form under "
        "its columns' headers (each field judged as it is typed, its error shown on its field; "
        "a start or goal the arm cannot reach said on its row; the scene file rules applied; "
        "ctrl+s applies)",
        ("Scene", "Choose a scene file or edit start, goal, obstacles (o)")),
    Key(("d",), "daemons", "Daemons", "the daemons on the network: follow another robot",
        ("Daemons", "List the daemons on the network, switch robot (d)")),
    Key(("l",), "lab", "Lab", "the lab view: every arm on the network, one row each (its keys "
        "below)", ("Lab view", "Every arm on the network, one row each (l)"),
        shown=False),  # not in the footer: it is full at 80 columns
    Key(("q",), "quit", "Quit", "quit", None),
)  # fmt: skip
# Textual's own key for its command palette (App.COMMAND_PALETTE_BINDING), in the README too
PALETTE_DESCRIPTION = "the command palette: every action above"

# the lab view's own keys (tui/lab.py); space and e are the app's, sent to the selected arm
LAB_KEYS: tuple[Key, ...] = (
    Key(("up",), "cursor(-1)", "Arm", "select an arm",
        ("Previous arm", "Select the arm above (up)"), "↑↓"),
    Key(("down",), "cursor(1)", "Arm", "select an arm",
        ("Next arm", "Select the arm below (down)"), shown=False),
    Key(("enter",), "follow", "Follow", "follow the selected arm in the single-arm view",
        ("Follow", "Follow the selected arm in the single-arm view (enter)")),
    Key(("S",), "stop_all", "Stop all",
        "stop all: a controlled stop to every arm at once, each answering within 2 s; its "
        "column says per arm: stopped, refused (the daemon's code), or not yours (no reply: "
        "behind an access-control router, an arm this login may not command)",
        ("Stop all", "Controlled stop of every arm this login may command (S)"), "S"),
    Key(("l", "escape"), "main", "Main", "back to the single-arm view, the arm it followed",
        ("Single-arm view", "Back to the arm followed (l or escape)")),
)  # fmt: skip


def bindings(keys: Iterable[Key] = KEYS) -> list[BindingType]:
    """BINDINGS of `keys` (the app's: KEYS), the first of an action's keys in the footer."""
    return [
        Binding(
            key,
            k.action,
            k.label,
            show=k.shown and i == 0,
            key_display=k.key_display if i == 0 else None,
            priority=k.priority,
        )
        for k in keys
        for i, key in enumerate(k.keys)
    ]
