"""The paper's Table 4 for labvolt: both of its cases executed on the fake robot at 10 Hz,
without the optimisation (the paper's unoptimised curve) and with it (the paper's particle
swarm, and our default planner), each from the case's start as measured; then
`labvolt report --table4` on the journal prints the paper's layout, its row beside ours.

    .venv/bin/python bench/table4.py [--margin-cm 0] [--keep DIR]

At margin 0, as the paper planned. The daemon checks the whole arm, so it refuses the
unoptimised curve wherever the arm would pass through a sphere (the paper's cases do): the
refusal is printed, and that row of ours stays empty.
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path[0] = str(Path(__file__).resolve().parent.parent)  # as bench/stream.py

import argparse
import subprocess
import tempfile
import threading
from dataclasses import dataclass
from typing import Any

from bench.harness import connect, home, running, wait_for
from cli.launch import labvolt_argv
from daemon.config import load_config
from daemon.journal import read_records
from daemon.journal_motions import motions_of
from daemon.report import report_motion
from planner.scene import load_scene

REPO = Path(__file__).resolve().parents[1]
CASES = ("paper_case1", "paper_case2")


@dataclass(frozen=True)
class Ran:
    """One motion asked of a case: the motion it ran, or the daemon's refusal."""

    case: str
    what: str
    motion_id: str | None = None
    refusal: str | None = None


def run_case(tmp: Path, case: str, margin_cm: float) -> tuple[Path, list[Ran]]:
    """One daemon and fake robot on the case's scene: to the start, then the case three
    times (unoptimised, our default planner, the paper's swarm), back to the start between."""
    scene_path = REPO / "scenes" / f"{case}.toml"
    scene = load_scene(scene_path)
    ran: list[Ran] = []
    env = {"LABVOLT_PLANNER__MARGIN_CM": str(margin_cm)}
    with running(tmp, scene_path, env=env) as r:
        client = connect(r.endpoint)
        try:
            modes: list[str] = []
            lock = threading.Lock()

            def on_state(s: dict[str, Any]) -> None:
                with lock:
                    modes.append(s["mode"])

            client.subscribe_json("state", on_state)
            home(client, lambda: modes[-1] if modes else None)

            def move(xyz: Any, options: dict[str, Any], what: str) -> Ran:
                body = {"target": {"xyz_cm": [float(v) for v in xyz]}, "options": options}
                reply = client.request_json("cmd/move", body, timeout=60)
                if not reply.get("ok"):
                    why = f"refused ({reply['error']['code']}): {reply['error']['message']}"
                    return Ran(case, what, refusal=why)
                wait_for(lambda: modes and modes[-1] == "moving", 10, f"{what} moving")
                wait_for(lambda: modes and modes[-1] == "idle", 120, f"{what} done")
                return Ran(case, what, motion_id=reply["motion_id"])

            # the paper's swarm last: of two "with" motions of a case, the table takes the last
            for what, options in (
                ("without optimisation", {"preset": "paper", "optimise": False}),
                ("with the default planner", {"preset": "default"}),
                ("with the paper's swarm", {"preset": "paper"}),
            ):
                move(scene.start_cm, {}, "to the start")
                ran.append(move(scene.goal_cm, options, what))
        finally:
            client.close()
    return r.journal, ran


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--margin-cm", type=float, default=0.0, help="the planner's margin (default 0)")
    p.add_argument("--keep", type=Path, help="keep the journals here")
    args = p.parse_args()
    arm = load_config().arm  # the bench's daemons run with the defaults
    with tempfile.TemporaryDirectory(prefix="labvolt-table4-") as tmp_dir:
        tmp = Path(tmp_dir)
        journal = (args.keep or tmp) / "table4.jsonl"
        journal.parent.mkdir(parents=True, exist_ok=True)
        ran: list[Ran] = []
        for case in CASES:
            (tmp / case).mkdir()
            j, of_case = run_case(tmp / case, case, args.margin_cm)
            ran += of_case
            with journal.open("a") as out:
                out.write(j.read_text())
        motions = motions_of(read_records(journal))
        for x in ran:  # each motion: planned against executed, from the journal alone
            motion = motions.by_id(x.motion_id) if x.motion_id is not None else None
            if motion is None:
                print(f"{x.case} {x.what}: {x.refusal}", flush=True)
                continue
            rep = report_motion(motion, arm)
            pl, ex = rep.planned, rep.executed
            print(
                f"{x.case} {x.what}: {x.motion_id}: {pl.length_cm:.3f} cm, {pl.duration_s:.3f} s "
                f"planned; {ex.length_cm:.3f} cm, {ex.duration_s:.3f} s executed "
                f"({100 * (ex.length_cm / pl.length_cm - 1):+.3f} % in length)",
                flush=True,
            )
        report = subprocess.run(
            [*labvolt_argv("report", "--journal", str(journal), "--table4")], cwd=REPO
        )
        return report.returncode


if __name__ == "__main__":
    sys.exit(main())
