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
import json
import subprocess
import tempfile
import threading
from typing import Any

from bench.harness import connect, home, running, wait_for
from cli.launch import labvolt_argv
from planner.scene import load_scene

REPO = Path(__file__).resolve().parents[1]
CASES = ("paper_case1", "paper_case2")


def run_case(tmp: Path, case: str, margin_cm: float) -> tuple[Path, list[str]]:
    """One daemon and fake robot on the case's scene: to the start, then the case three
    times (unoptimised, the paper's swarm, the default), back to the start between them."""
    scene_path = REPO / "scenes" / f"{case}.toml"
    scene = load_scene(scene_path)
    said: list[str] = []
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

            def move(xyz: Any, options: dict[str, Any], what: str) -> None:
                body = {"target": {"xyz_cm": [float(v) for v in xyz]}, "options": options}
                reply = client.request_json("cmd/move", body, timeout=60)
                if not reply.get("ok"):
                    said.append(
                        f"{case} {what}: refused ({reply['error']['code']}): "
                        f"{reply['error']['message']}"
                    )
                    return
                wait_for(lambda: modes and modes[-1] == "moving", 10, f"{what} moving")
                wait_for(lambda: modes and modes[-1] == "idle", 120, f"{what} done")
                if what != "to the start":
                    said.append(f"{case} {what}: motion {reply['motion_id']}")

            # the paper's swarm last: of two "with" motions of a case, the table takes the last
            for what, options in (
                ("without optimisation", {"preset": "paper", "optimise": False}),
                ("with the default planner", {"preset": "default"}),
                ("with the paper's swarm", {"preset": "paper"}),
            ):
                move(scene.start_cm, {}, "to the start")
                move(scene.goal_cm, options, what)
        finally:
            client.close()
    return r.journal, said


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--margin-cm", type=float, default=0.0, help="the planner's margin (default 0)")
    p.add_argument("--keep", type=Path, help="keep the journals here")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="labvolt-table4-") as tmp_dir:
        tmp = Path(tmp_dir)
        journal = (args.keep or tmp) / "table4.jsonl"
        journal.parent.mkdir(parents=True, exist_ok=True)
        lines: list[str] = []
        for case in CASES:
            (tmp / case).mkdir()
            j, said = run_case(tmp / case, case, args.margin_cm)
            lines += said
            with journal.open("a") as out:
                out.write(j.read_text())
        for line in lines:  # each motion: planned against executed, from the journal alone
            if ": refused" in line:
                print(line, flush=True)
                continue
            head, mid = line.rsplit(" motion ", 1)
            out = subprocess.run(
                [*labvolt_argv("report", "--journal", str(journal), "--motion", mid, "--json")],
                cwd=REPO, capture_output=True, text=True, check=True,
            )  # fmt: skip
            doc = json.loads(out.stdout)
            pl, ex = doc["planned"], doc["executed"]
            print(
                f"{head} {mid}: {pl['length_cm']:.3f} cm, {pl['duration_s']:.3f} s planned; "
                f"{ex['length_cm']:.3f} cm, {ex['duration_s']:.3f} s executed "
                f"({100 * (ex['length_cm'] / pl['length_cm'] - 1):+.3f} % in length)",
                flush=True,
            )
        report = subprocess.run(
            [*labvolt_argv("report", "--journal", str(journal), "--table4")], cwd=REPO
        )
        return report.returncode


if __name__ == "__main__":
    sys.exit(main())
