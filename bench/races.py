"""The two motion races, run many times against the real daemon and fake robot.

    .venv/bin/python bench/races.py [--runs 50]

1. A move, then its replacement (`replace: true`) 0.5-1.5 s later.
2. A move; its replacement from one session; 0.1-0.3 s later `cmd/stop` from another.

For each race: how many replies were errors while RUNs followed (must be 0), how many RUNs
followed an acknowledged stop (must be 0), the modes published while RUNs flowed (must be
only moving/stopping), motions with an outcome but no `motion_started` in the journal, and
how often the slot was not free afterwards. Each trial is judged from the fake robot's record
(tests/fixtures_races.py), on one rig per race (homed once).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import argparse
import collections
import random
import tempfile
import time

from daemon.wire.client import Client
from tests.conftest import Watch, home, make_rig
from tests.fixtures_races import Trial, replace_while_moving, stop_during_replacement_plan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    rows = []
    all_trials: list[Trial] = []
    for name in ("replace while moving", "stop during the replacement's plan"):
        trials: list[Trial] = []
        t0 = time.monotonic()
        with tempfile.TemporaryDirectory() as tmp, make_rig(Path(tmp)) as rig:
            client, other = Client(connect=[rig.endpoint]), Client(connect=[rig.endpoint])
            try:
                assert client.wait_alive(30) and other.wait_alive(30)
                watch = Watch(client)
                home(client, watch)
                for _ in range(args.runs):
                    if name.startswith("replace"):
                        t = replace_while_moving(rig, client, watch, rng.uniform(0.5, 1.5))
                    else:
                        t = stop_during_replacement_plan(
                            rig, client, other, watch, rng.uniform(0.1, 0.3)
                        )
                    trials.append(t)
                    print(".", end="", flush=True)
            finally:
                client.close()
                other.close()
        all_trials += trials
        replies = collections.Counter(f"{k}={v}" for t in trials for k, v in t.replies.items())
        modes = set().union(*(t.modes_while_running for t in trials))
        rows.append(
            (
                name, len(trials), sum(t.error_then_runs > 0 for t in trials),
                sum(t.error_then_runs for t in trials), sum(t.runs_after_stop for t in trials),
                "/".join(sorted(modes)), sum(len(t.unjournalled) for t in trials),
                sum(not t.slot_free_after for t in trials), time.monotonic() - t0,
                ", ".join(f"{k} {n}" for k, n in sorted(replies.items())),
            )
        )  # fmt: skip
        print()
    print(
        "| race | runs | error replies with RUNs after | RUNs after them | RUNs after an "
        "acknowledged stop | modes published while RUNs flowed | unjournalled motions | "
        "slot not free after | time s |"
    )
    print("|---|---:|---:|---:|---:|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]} | {r[5]} | {r[6]} | {r[7]} | "
              f"{r[8]:.0f} |")  # fmt: skip
    for r in rows:
        print(f"replies, {r[0]}: {r[9]}")
    for t in all_trials:
        if t.slot_refusal:
            print(f"a jog at rest afterwards was refused: {t.slot_refusal}")


if __name__ == "__main__":
    main()
