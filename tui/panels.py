"""The main screen's text panels, each drawn from the model by its `show` (Static's own
`update` takes the content): the top bar, the banner, the joints, tool and link lines, the
motion's progress, the plan and the last refusal."""

from __future__ import annotations

import time

from rich.text import Text
from textual.widgets import ProgressBar, Static

from drivers.labvolt5250.joints import JOINTS
from tui.model import MODE_STYLE, JointRange, Model, bar

STALE_S = 1.5  # no state for this long while the daemon is alive: said on the banner


class Panel(Static):
    """A line or block of text whose height app.tcss fixes: redrawn only when the text
    changed (10 Hz of identical text is free), with no layout pass (which costs far more
    than the text itself)."""

    def __init__(self, *, id: str | None = None) -> None:
        super().__init__(id=id)
        self._shown: str | None = None

    def put(self, content: Text) -> None:
        key = repr(content)
        if key != self._shown:
            self._shown = key
            self.update(content, layout=False)


class TopBar(Panel):
    def show(self, m: Model) -> None:
        mode = str(m.mode)
        t = Text(" labvolt ", style="bold")
        t.append(f"labvolt/{m.robot} @ {m.where} ", style="grey70")
        t.append(f" {mode.upper()} ", style=MODE_STYLE.get(mode, "bold"))
        if m.task is not None:
            t.append(f"  scene {m.task.name}", style="grey70")
        others = sorted(m.robots - {m.robot})
        if others:
            t.append(f"  daemons: {', '.join(others)} (d; l: lab view)", style="grey70")
        self.put(t)


class Banner(Panel):
    def show(self, m: Model, state_at: float | None) -> None:
        """`state_at`: when the last state came (time.monotonic()), if the UI is live and
        the daemon alive; a state older than STALE_S is said."""
        b = m.banner()
        if b is None and state_at is not None:
            age = time.monotonic() - state_at
            if age > STALE_S:
                b = (f"no state from the daemon for {age:.0f} s", "bold black on yellow")
        self.set_class(b is not None, "-shown")
        if b is not None:
            self.put(Text(b[0], justify="center"))
            self.styles.background = b[1].split(" on ")[-1]
            self.styles.color = b[1].split(" on ")[0].split()[-1]


class Joints(Panel):
    """Each joint's angle and where it sits between its limits; the gripper's width."""

    def __init__(self, ranges: dict[str, JointRange], *, id: str) -> None:
        super().__init__(id=id)
        self.ranges = ranges

    def show(self, m: Model, selected: int) -> None:
        st = m.state
        j = st.joints_deg if st is not None else None
        t = Text()
        bar_w = max(self.size.width - 23, 5)
        for i, name in enumerate(JOINTS):
            sel = i == selected
            t.append("▶ " if sel else "  ", style="bold cyan")
            t.append(f"{name:<11}", style="bold" if sel else "")
            rng = self.ranges[name]
            if j is None:
                t.append("     –   \n")
                continue
            v = float(getattr(j, name))
            shown = v
            if rng.relative_to is not None:
                v = v - float(getattr(j, rng.relative_to))
            t.append(f"{shown:8.2f}° ")
            t.append_text(bar(v, rng.low, rng.high, bar_w))
            t.append("\n")
        g = st.gripper_mm if st is not None else None
        rng = self.ranges["gripper"]
        t.append(f"  {'gripper':<11}")
        if g is None:
            t.append("     –")
        else:
            t.append(f"{g:7.2f}mm ")
            t.append_text(bar(g, rng.low, rng.high, bar_w))
        self.put(t)


class ToolLine(Panel):
    def show(self, m: Model) -> None:
        st = m.state
        tool = Text("  tool ", style="grey70")
        tcp = st.tcp_cm if st is not None else None
        tool.append("–" if tcp is None else f"{tcp[0]:.2f} {tcp[1]:.2f} {tcp[2]:.2f} cm")
        if st is not None and st.joints_deg is not None:
            tool.append(f" pitch {st.joints_deg.wrist_pitch:.1f}°")
        self.put(tool)


class LinkLine(Panel):
    def show(self, m: Model) -> None:
        st = m.state
        link = Text("  link ", style="grey70")
        if st is not None:
            ls = st.link
            link.append(
                f"{ls.rate_hz:.1f} Hz p99 {ls.period_jitter_p99_ms:.2f} ms "
                f"tx {100 * ls.tx_utilization:.0f}% "
            )
            link.append(f"err {ls.errors}", style="bold red" if ls.errors else "")
        else:
            link.append("–")
        self.put(link)


class ProgressLabel(Panel):
    def show(self, m: Model) -> None:
        label, _ = m.progress()
        self.put(Text(label or "no motion", style="" if label else "grey50"))


class Progress(ProgressBar):
    def __init__(self, *, id: str) -> None:
        super().__init__(total=100, show_eta=False, id=id)
        self._shown: float | None = None

    def show(self, m: Model) -> None:
        _, frac = m.progress()
        pct = 0.0 if frac is None else round(100 * frac, 1)
        if self._shown != pct:
            self._shown = pct
            self.update(progress=pct)


def first_steps(mode: str) -> str:
    """What the plan's place says before there is a plan: what to press next."""
    if mode == "unhomed":
        return "no plan yet: h homes first (then p plans, enter runs)"
    if mode == "homing":
        return "no plan yet: homing (then p plans, enter runs)"
    return "no plan yet: p plans, enter runs"


class PlanPanel(Panel):
    def show(self, m: Model) -> None:
        t = Text()
        if m.plan is None:
            t.append(first_steps(str(m.mode)), style="grey50")
        else:
            p = m.plan.plan
            # the length of the tool point's path, of a plan for the whole arm (or the tool
            # point alone) from the arm's measured pose: not the figures of a scene file's
            # plan from its start (README, "Case 2's length")
            t.append(m.plan.what, style="bold")
            t.append(f"  {p.duration_s:.2f} s  {p.plan_time_s * 1e3:.0f} ms to plan\n")
            t.append(f"  {p.length_cm:.3f} cm {p.planned_for}, from measured pose\n")
            arm = "–" if p.arm_clearance_cm is None else f"{p.arm_clearance_cm:.3f}"
            t.append(f"  clearance tool {p.min_clearance_cm:.3f}  arm {arm} cm\n")
            unopt = m.task.unoptimised_length_cm() if m.task is not None else None
            if m.plan.of_task and unopt is not None:
                gain = 100.0 * (p.length_cm - unopt) / unopt
                t.append("  Table 3 ", style="bold")
                t.append(f"unopt. {unopt:.3f} → {p.length_cm:.3f} cm {gain:+.1f}%")
            elif not m.plan.of_task:
                t.append("  not from the task's start: no Table 3", style="grey50")
        self.put(t)


class Refusal(Panel):
    def show(self, m: Model) -> None:
        self.put(Text(m.refusal or ""))
