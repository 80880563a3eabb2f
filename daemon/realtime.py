"""Real-time scheduling for the threads that keep the arm's timing: the control loop and the
serial reader.

On a busy machine (planning, many clients, other programs) a normal-priority thread can wait
tens of milliseconds for a CPU after its sleep ends; a SCHED_FIFO thread runs as soon as it
wakes (as ros2_control's controller manager asks for its loop). It needs the CAP_SYS_NICE
capability (root, or `LimitRTPRIO=` / `AmbientCapabilities=CAP_SYS_NICE` in a systemd
unit); without it the threads run at normal priority and the daemon says so at start-up.

Python threads also share the GIL: `sys.setswitchinterval` bounds how long a woken loop waits
for it while another thread runs bytecode (5 ms by default; the daemon sets
`control.gil_switch_interval_s`).
"""

from __future__ import annotations

import os


def promote_current_thread(priority: int | None) -> str | None:
    """SCHED_FIFO at `priority` (1..99) for the calling thread; why not, if it could not."""
    if priority is None:
        return "control.realtime_priority is unset"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return "no permission for SCHED_FIFO (needs CAP_SYS_NICE): normal priority"
    except (OSError, AttributeError) as exc:
        return f"SCHED_FIFO unavailable ({exc}): normal priority"
    return None
