"""The paper's scenes planned by other commits of this planner, back to back with this one:
CPU time per plan, since on a shared machine only a comparison in one run means anything.

    .venv/bin/python bench/versus.py 31236f7 7b904f2      # those commits against the checkout
    .venv/bin/python bench/versus.py 7b904f2 --runs 15 --rounds 3
    .venv/bin/python bench/versus.py 2f6a64e --unseen     # which unseen scenes' plans changed

Each commit is exported (`git archive`) to a temporary folder and timed in a child process
of its own, with that folder first on the path; the commits take turns, round by round, so
a drift of the machine's speed falls on all of them alike. A row: `default` preset, CPU
median of `--runs` plans, averaged over the rounds; the whole arm's length says the plans
are the same (or not) across commits. With `--unseen`, instead: bench/unseen.py's 40
scenes planned once each by every commit (tool point and whole arm), and the scenes whose
length differs from the checkout's by more than SAME_CM.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# What the child runs (the planner API every commit since the paper presets shares).
TIMING = """
import json, statistics, sys, time
from drivers.labvolt5250.model import ArmModel
from planner.plan import plan_path
from planner.scene import load_scene
runs = int(sys.argv[1])
arm = ArmModel()
out = {}
for case in ("paper_case1", "paper_case2"):
    scene = load_scene(f"scenes/{case}.toml")
    for name, margin, whole in (("margin 0", 0.0, False), ("margin 1 cm", 1.0, False),
                                ("whole arm, margin 0", 0.0, True)):
        times, length = [], 0.0
        for _ in range(runs):
            t0 = time.process_time()
            plan = plan_path(scene, arm, "default", whole_arm=whole, margin_cm=margin)
            times.append(time.process_time() - t0)
            length = plan.length_cm
        out[f"{case}|{name}"] = [statistics.median(times), length]
print(json.dumps(out))
"""

UNSEEN = """
import json, sys, time
from bench.unseen import scenes
from drivers.labvolt5250.model import ArmModel
from planner.plan import plan_path
arm = ArmModel()
out = {}
for i, scene in enumerate(scenes()):
    for name, whole in (("tool point", False), ("whole arm", True)):
        t0 = time.process_time()
        plan = plan_path(scene, arm, "default", whole_arm=whole)
        out[f"{i}|{name}"] = [time.process_time() - t0, plan.length_cm]
print(json.dumps(out))
"""
SAME_CM = 1e-6


def export(rev: str, into: Path) -> Path:
    """The tree of commit `rev` in a folder of its own; the checkout itself for "HEAD"."""
    if rev == "HEAD":
        return ROOT
    folder = into / rev
    folder.mkdir()
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", "--format=tar", rev],
        check=True,
        capture_output=True,
    ).stdout
    tar_path = into / f"{rev}.tar"
    tar_path.write_bytes(archive)
    with tarfile.open(tar_path) as tar:
        tar.extractall(folder, filter="data")
    return folder


def time_tree(tree: Path, runs: int, script: str = TIMING) -> dict[str, list[float]]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    done = subprocess.run(
        [sys.executable, "-c", script, str(runs)],
        cwd=tree,
        env=env,
        check=True,
        capture_output=True,
        text=True,
    )
    result: dict[str, list[float]] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("revs", nargs="+", help="commits to time against the checkout")
    p.add_argument("--runs", type=int, default=15, help="plans a case per round (default 15)")
    p.add_argument("--rounds", type=int, default=2, help="alternating rounds (default 2)")
    p.add_argument("--unseen", action="store_true", help="compare the unseen scenes' plans")
    args = p.parse_args()
    revs = [*args.revs, "HEAD"]
    if args.unseen:
        return compare_unseen(revs)
    with tempfile.TemporaryDirectory(prefix="labvolt-versus-") as tmp:
        trees = {rev: export(rev, Path(tmp)) for rev in revs}
        seen: dict[str, list[dict[str, list[float]]]] = {rev: [] for rev in revs}
        for _ in range(args.rounds):
            for rev in revs:
                seen[rev].append(time_tree(trees[rev], args.runs))
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    label = {rev: ("this checkout" if rev == "HEAD" else rev) for rev in revs}
    print(f"\nCPU ms per plan (`default`, median of {args.runs}, mean of {args.rounds} rounds)")
    print("| case | margin 0 | margin 1 cm | whole arm, margin 0 |")
    print("|---|---:|---:|---:|")
    for case in ("paper_case1", "paper_case2"):
        for rev in revs:
            ms = [
                statistics.mean(r[f"{case}|{name}"][0] for r in seen[rev]) * 1e3
                for name in ("margin 0", "margin 1 cm", "whole arm, margin 0")
            ]
            whole = seen[rev][-1][f"{case}|whole arm, margin 0"][1]
            print(
                f"| {case.replace('paper_', '')}, {label[rev]} | {ms[0]:.1f} ms "
                f"| {ms[1]:.1f} ms | {ms[2]:.1f} ms ({whole:.4f} cm) |"
            )
    print(f"\nload average {load} on {os.cpu_count()} CPUs")
    return 0


def compare_unseen(revs: list[str]) -> int:
    with tempfile.TemporaryDirectory(prefix="labvolt-versus-") as tmp:
        seen = {rev: time_tree(export(rev, Path(tmp)), 1, UNSEEN) for rev in revs}
    here = seen["HEAD"]
    for rev in revs[:-1]:
        for name in ("tool point", "whole arm"):
            keys = [k for k in here if k.endswith(f"|{name}")]
            changed = [k for k in keys if abs(seen[rev][k][1] - here[k][1]) > SAME_CM]
            cpu = [statistics.median(seen[r][k][0] for k in keys) * 1e3 for r in (rev, "HEAD")]
            print(
                f"{name}: {len(changed)} of {len(keys)} scenes differ from {rev} by more than "
                f"{SAME_CM:g} cm; median CPU {cpu[0]:.1f} ms ({rev}) / {cpu[1]:.1f} ms (checkout)"
            )
            for k in changed:
                a, b = seen[rev][k][1], here[k][1]
                print(
                    f"  scene {k.split('|')[0]}: {a:.4f} -> {b:.4f} cm ({100 * (b / a - 1):+.2f} %)"
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
