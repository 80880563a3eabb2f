"""Real-time scheduling for the threads that keep the arm's timing: the control loop and the
serial reader.

On a busy machine (planning, many clients, other programs) a normal-priority thread can wait
tens of milliseconds for a CPU after its sleep ends; a SCHED_FIFO thread runs as soon as it
wakes (as ros2_control's controller manager asks for its loop). It needs the CAP_SYS_NICE
capability (root, or `LimitRTPRIO=` / `AmbientCapabilities=CAP_SYS_NICE` in a systemd
unit); without it the threads run at normal priority and the daemon says so at start-up.

The daemon's other threads (Zenoh's, the event loop, the journal's) ask for a niceness of
`control.process_nice` (below 0 needs the same capability): they answer requests and carry
the `state` stream, and should win the CPU from the programs that load the machine.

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


def renice_this_thread(nice: int | None) -> str | None:
    """Set the calling thread's niceness (threads it starts inherit it); why not, if not."""
    if nice is None:
        return "control.process_nice is unset"
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except PermissionError:
        return f"no permission for niceness {nice} (needs CAP_SYS_NICE)"
    except OSError as exc:
        return f"niceness {nice} unavailable ({exc})"
    return None


def realtime_problem(priority: int | None) -> str | None:
    """Why threads of this process could not run SCHED_FIFO at `priority` (None: they can),
    found out on a short-lived thread of its own."""
    import threading

    result: list[str | None] = []
    probe = threading.Thread(target=lambda: result.append(promote_current_thread(priority)))
    probe.start()
    probe.join()
    return result[0]
