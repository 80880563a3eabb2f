"""The planner on scenes it never saw: 40 random scenes of its own family, against OMPL and the best
known path, in one run.

    .venv/bin/python bench/unseen.py              # full run (~15-20 minutes on 2 cores)
    .venv/bin/python bench/unseen.py --quick      # 6 scenes, fewer runs: a smoke run

The scene family (its own generator and seed, `scenes()`): start and goal 30+ cm apart in
x 20-50, y -35..35, z 12-35 cm, both reachable with the tool pointing down; 30 scenes with
2-5 spheres of 3-7 cm diameter crowding the straight line (centres within 0.8 radius of it),
10 with 6-10 spheres of 5-10 cm scattered around it (centres within 10 cm); every sphere
keeps 1 cm from the arm's links at start and goal. Margin 0.

Rows (tool point unless said): `default` (5 seeds a scene: same plan whatever the seed?),
`default` with the whole arm (3 seeds), `paper` (1 run), OMPL AORRTC 0.05 s and 0.5 s on the
point robot (3 runs each), and the whole-arm peers: OMPL AORRTC 0.5 s and RRTConnect +
simplify in the joint space with the planner's capsule checks (3 runs each; bench/ompl_peers).
Gaps are to the best known tool path: bench/lower_bound.py's multi-start with every method's
answer as one more start, each re-polished at 200/400 segments (for the whole arm a loose
bound: the arm needs more room). Checks: every plan's exact tool clearance, its whole-arm
clearance against a brute-force one (4000 poses, 200 points a link), every trajectory sample
within the joint limits; OMPL's tool polylines are "executable" when every point 0.25 cm
apart has a tool pitch (1 deg grid) within every joint limit. Times are wall clock on a
shared machine: medians and ratios of one run; lengths do not vary.
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import argparse
import functools
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from bench.lower_bound import polyline_clearance, shortest_path
from bench.planner import load_note
from drivers.labvolt5250.model import ArmModel, IKError
from planner import clearance
from planner.plan import plan_path
from planner.presets import Preset
from planner.results import Plan, PlanError
from planner.scene import Obstacles, PlannerSettings, Scene

FloatArray = NDArray[np.float64]

SCENE_SEED = 9  # the family docs/benchmarks.md reports
CROWDED, SCATTERED = 30, 10
LOW, HIGH = np.array([20.0, -35.0, 12.0]), np.array([50.0, 35.0, 35.0])
MIN_SPAN_CM = 30.0
ENDPOINT_ARM_CLEARANCE_CM = 1.0  # every sphere this far from the arm's links at start and goal


def _arm_clear_at(arm: ArmModel, xyz: FloatArray, spheres: Obstacles) -> bool:
    """The arm at xyz (pitch -90) keeps ENDPOINT_ARM_CLEARANCE_CM from every sphere."""
    (pose,) = arm.ik(xyz, -90.0)[:1]
    lp = arm.link_points(pose.as_array()[None])
    r = arm.radii
    lr = np.array([r.upper_arm_cm, r.forearm_cm, r.gripper_cm])
    clr = clearance.capsule_sphere_clearance(
        lp[:, :-1], lp[:, 1:], lr, spheres.centers_cm, spheres.radii_cm
    )
    return bool(clr.min() >= ENDPOINT_ARM_CLEARANCE_CM)


def _endpoints(arm: ArmModel, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    while True:
        a, b = rng.uniform(LOW, HIGH), rng.uniform(LOW, HIGH)
        if np.linalg.norm(b - a) < MIN_SPAN_CM:
            continue
        try:
            arm.ik(a, -90.0)
            arm.ik(b, -90.0)
        except IKError:
            continue
        return a, b


def _perpendicular(axis: FloatArray, rng: np.random.Generator) -> FloatArray:
    v = rng.normal(size=3)
    v -= (v @ axis) * axis
    out: FloatArray = v / np.linalg.norm(v)
    return out


def _scene(arm: ArmModel, rng: np.random.Generator, crowded: bool) -> Scene:
    while True:
        a, b = _endpoints(arm, rng)
        axis = (b - a) / np.linalg.norm(b - a)
        if crowded:
            k = int(rng.integers(2, 6))
            diameters = rng.uniform(3.0, 7.0, k)
            ts = np.sort(rng.uniform(0.2, 0.8, k))
            # the centre within 0.8 radius of the line: the line is blocked
            offsets = rng.uniform(0.0, 0.8, k) * 0.5 * diameters
        else:
            k = int(rng.integers(6, 11))
            diameters = rng.uniform(5.0, 10.0, k)
            ts = np.sort(rng.uniform(0.1, 0.9, k))
            offsets = rng.uniform(0.0, 10.0, k)
        centers = [
            a + t * (b - a) + off * _perpendicular(axis, rng)
            for t, off in zip(ts, offsets, strict=True)
        ]
        spheres = Obstacles.of_diameters(centers, diameters)
        if _arm_clear_at(arm, a, spheres) and _arm_clear_at(arm, b, spheres):
            return Scene(a, b, spheres, planner=PlannerSettings(margin_cm=0.0))


def scenes(seed: int = SCENE_SEED, count: int = CROWDED + SCATTERED) -> list[Scene]:
    """The benchmark's scenes: the first 3/4 crowded, the rest scattered."""
    arm = ArmModel()
    rng = np.random.default_rng(seed)
    crowded = round(count * CROWDED / (CROWDED + SCATTERED))
    return [_scene(arm, rng, i < crowded) for i in range(count)]


# ---- the runs -----------------------------------------------------------------------------


@dataclass
class Method:
    """One row: every run's length (nan: failed), time, and per-run checks."""

    name: str
    lengths: list[list[float]] = field(default_factory=list)  # per scene, per run
    times: list[float] = field(default_factory=list)
    cpu: list[float] = field(default_factory=list)  # this process's CPU time of each run
    ok: list[bool] = field(default_factory=list)  # per run: collision-free and within limits
    executable: list[list[bool]] = field(default_factory=list)  # per scene, per run (OMPL)
    notes: list[str] = field(default_factory=list)
    polylines: list[list[FloatArray]] = field(default_factory=list)  # answers, for the bound

    def best(self, i: int) -> float:
        v = [x for x in self.lengths[i] if np.isfinite(x)]
        return min(v) if v else float("nan")

    def median_length(self, i: int) -> float:
        v = [x for x in self.lengths[i] if np.isfinite(x)]
        return float(statistics.median(v)) if v else float("nan")


def dense_arm_clearance(arm: ArmModel, scene: Scene, plan: Plan) -> float:
    """Brute force: 4000 poses along the curve at the plan's pitch, 200 points on every link
    (no capsule code), against every sphere and the table."""
    s = np.linspace(0, 1, 4000)
    q, ok = arm.ik_array(plan.points_at(s), plan.pitch_at(s))
    if not ok.all():
        return float("-inf")
    lp = arm.link_points(q)
    radii = [arm.radii.upper_arm_cm, arm.radii.forearm_cm, arm.radii.gripper_cm]
    lam = np.linspace(0, 1, 200)[None, :, None]
    best = np.inf
    for k, r in enumerate(radii):
        seg = lp[:, k, None, :] + lam * (lp[:, k + 1, None, :] - lp[:, k, None, :])
        best = min(best, float(seg[..., 2].min()) - r - scene.table_z_cm)
        for c, rs in zip(scene.obstacles.centers_cm, scene.obstacles.radii_cm, strict=True):
            best = min(best, float(np.linalg.norm(seg - c, axis=-1).min()) - r - rs)
    return best


def within_limits(arm: ArmModel, plan: Plan) -> bool:
    return bool(arm.limit_excess_deg(plan.trajectory.joints).max() == 0.0)


def executable_polyline(arm: ArmModel, points: FloatArray) -> bool:
    """Every point 0.25 cm apart along the polyline has a tool pitch (1 deg grid) that keeps
    every joint limit: a lenient test (the pitch may jump between neighbours)."""
    seg = np.diff(points, axis=0)
    n = np.maximum(1, np.ceil(np.linalg.norm(seg, axis=1) / 0.25).astype(int))
    steps = [np.linspace(0, 1, k, endpoint=False)[:, None] for k in n]
    pts = np.vstack([p + lam * d for p, d, lam in zip(points, seg, steps, strict=False)])
    pts = np.vstack([pts, points[-1:]])
    grid = np.arange(-180.0, 180.0, 1.0)
    q, ok = arm.ik_array(np.repeat(pts, grid.size, 0), np.tile(grid, pts.shape[0]), elbow_up=True)
    good = (ok & (arm.limit_excess_deg(q) == 0)).reshape(pts.shape[0], grid.size)
    return bool(good.any(axis=1).all())


def run_planner(
    method: Method,
    arm: ArmModel,
    scenes_: Sequence[Scene],
    preset: Preset,
    *,
    whole: bool,
    seeds: Sequence[int],
) -> list[list[Plan | None]]:
    plans: list[list[Plan | None]] = []
    for scene in scenes_:
        row: list[Plan | None] = []
        lengths: list[float] = []
        pts: list[FloatArray] = []
        for seed in seeds:
            c0 = time.process_time()
            try:
                p = plan_path(scene, arm, preset, whole_arm=whole, seed=seed)
            except PlanError as err:
                method.notes.append(f"{err.code}: {err.message}")
                row.append(None)
                lengths.append(float("nan"))
                method.ok.append(False)
                continue
            method.cpu.append(time.process_time() - c0)
            row.append(p)
            lengths.append(p.length_cm)
            method.times.append(p.plan_time_s)
            free = (p.min_clearance_cm is None or p.min_clearance_cm >= 0.0) and within_limits(
                arm, p
            )
            if whole:
                free = free and dense_arm_clearance(arm, scene, p) >= 0.0
            method.ok.append(free)
            pts.append(p.points_at(np.linspace(0, 1, 401)))
        method.lengths.append(lengths)
        method.polylines.append(pts[:1])
        plans.append(row)
    return plans


def run_tool_peer(
    method: Method,
    arm: ArmModel,
    scenes_: Sequence[Scene],
    planner: str,
    budget: float,
    runs: int,
) -> None:
    from bench import ompl_peers

    for scene in scenes_:
        lengths: list[float] = []
        pts: list[FloatArray] = []
        execs: list[bool] = []
        for _ in range(runs):
            c0 = time.process_time()
            r = ompl_peers.solve(
                scene.start_cm,
                scene.goal_cm,
                scene.obstacles.centers_cm,
                scene.obstacles.radii_cm,
                planner,
                budget,
            )
            method.cpu.append(time.process_time() - c0)
            method.times.append(r.time_s)
            if not r.solved:
                # OMPL refuses a free straight line ("zero-length path"): that line is its answer
                line = np.array([scene.start_cm, scene.goal_cm])
                free = (
                    polyline_clearance(line, scene.obstacles.centers_cm, scene.obstacles.radii_cm)
                    >= 0
                )
                r = (
                    replace(
                        r,
                        solved=free,
                        length_cm=float(np.linalg.norm(line[1] - line[0])),
                        points=line,
                    )
                    if free
                    else r
                )
            if not r.solved:
                lengths.append(float("nan"))
                execs.append(False)
                method.ok.append(False)
                continue
            lengths.append(r.length_cm)
            pts.append(r.points)
            execs.append(executable_polyline(arm, r.points))
            method.ok.append(
                polyline_clearance(r.points, scene.obstacles.centers_cm, scene.obstacles.radii_cm)
                >= 0
                and execs[-1]
            )
        method.lengths.append(lengths)
        method.polylines.append(pts)
        method.executable.append(execs)


def run_arm_peer(
    method: Method,
    arm: ArmModel,
    scenes_: Sequence[Scene],
    plans: Sequence[Sequence[Plan | None]],
    planner: str,
    budget: float,
    simplify: bool,
    runs: int,
) -> None:
    """Between the same poses as the whole-arm plans (their end pitches, elbow up)."""
    from bench import ompl_peers

    for scene, row in zip(scenes_, plans, strict=True):
        ref = next((p for p in row if p is not None), None)
        if ref is None:
            method.lengths.append([float("nan")] * runs)
            continue
        q = [
            arm.ik_array(x[None], np.array([w]), elbow_up=True)[0][0]
            for x, w in ((scene.start_cm, ref.pitch_deg[0]), (scene.goal_cm, ref.pitch_deg[1]))
        ]
        lengths = []
        for _ in range(runs):
            c0 = time.process_time()
            r = ompl_peers.solve_joint_space(
                arm, q[0], q[1], scene.obstacles.centers_cm, scene.obstacles.radii_cm,
                scene.table_z_cm, 0.0, planner, budget, simplify=simplify,
            )  # fmt: skip
            method.cpu.append(time.process_time() - c0)
            method.times.append(r.time_s)
            lengths.append(r.length_cm if r.solved else float("nan"))
            method.ok.append(r.solved and r.arm_clearance_cm >= 0.0)
        method.lengths.append(lengths)


# ---- the table ----------------------------------------------------------------------------


def _pct(values: Sequence[float], q: float) -> float:
    v = [x for x in values if np.isfinite(x)]
    return float(np.percentile(v, q)) if v else float("nan")


def _gaps(method: Method, bound: Sequence[float]) -> list[float]:
    return [
        100.0 * (x - b) / b
        for lengths, b in zip(method.lengths, bound, strict=True)
        for x in lengths
        if np.isfinite(x)
    ]


def table(methods: Sequence[tuple[Method, str]], bound: Sequence[float]) -> list[str]:
    out = [
        "| method | collision-free, in limits | median gap | worst gap | median time | p90 time "
        "| median CPU |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for m, label in methods:
        gaps = _gaps(m, bound)
        runs = sum(len(v) for v in m.lengths)
        times = m.times
        out.append(
            f"| {label} | {sum(m.ok)}/{runs} | {_pct(gaps, 50):+.4f} % | "
            f"{max(gaps, default=float('nan')):+.3f} % | {_ms(_pct(times, 50))} | "
            f"{_ms(_pct(times, 90))} | {_ms(_pct(m.cpu, 50))} |"
        )
    return out


def verdicts(
    tool: Method,
    whole: Method,
    peers: Sequence[tuple[Method, str]],
    arm_peers: Sequence[tuple[Method, str]],
    bound: Sequence[float],
) -> list[str]:
    """The targets for unseen scenes, measured in this run."""
    out: list[str] = []
    gaps = _gaps(tool, bound)
    med, worst = _pct(gaps, 50), max(gaps, default=float("nan"))
    t50, t90 = _pct(tool.times, 50), _pct(tool.times, 90)
    runs = sum(len(v) for v in tool.lengths)
    same = sum(1 for v in tool.lengths if np.isfinite(v).all() and max(v) - min(v) < 1e-9)
    out.append(
        f"- tool point: median gap {med:+.4f} % (<= 0.01 %: {_verdict(med <= 0.01)}), worst "
        f"{worst:+.4f} % (<= 0.1 %: {_verdict(worst <= 0.1)}); median {_ms(t50)} (<= 30 ms: "
        f"{_verdict(t50 <= 0.030)}), p90 {_ms(t90)} (<= 100 ms: {_verdict(t90 <= 0.100)}); "
        f"collision-free and within the limits {sum(tool.ok)}/{runs} "
        f"({_verdict(sum(tool.ok) == runs)}); the same length whatever the seed on "
        f"{same}/{len(tool.lengths)} scenes"
    )
    by = {m.name: m for m, _ in peers}
    ao = by.get("OMPL AORRTC 0.5 s")
    if ao is not None:
        worse, counted, excess = 0, 0, []
        for i in range(len(tool.lengths)):
            ex = [x for x, e in zip(ao.lengths[i], ao.executable[i], strict=True) if e]
            ex = [x for x in ex if np.isfinite(x)]
            if not ex:
                continue
            counted += 1
            rel = 100.0 * (max(tool.lengths[i]) - min(ex)) / min(ex)
            excess.append(rel)
            worse += rel > 0.01
        fast = by.get("OMPL AORRTC 0.05 s")
        ratio = t50 / _pct(fast.times, 50) if fast is not None else float("nan")
        out.append(
            f"- vs AORRTC 0.5 s's executable answers ({counted} scenes): longer by more than "
            f"0.01 % on {worse} (target 0: {_verdict(worse == 0)}), at most "
            f"{max(excess, default=float('nan')):+.4f} %; median plan time / AORRTC 0.05 s's "
            f"= {ratio:.2f}"
        )
    wruns = sum(len(v) for v in whole.lengths)
    w50, w90 = _pct(whole.times, 50), _pct(whole.times, 90)
    out.append(
        f"- whole arm: collision-free for every link and within the limits {sum(whole.ok)}/"
        f"{wruns}; median {_ms(w50)} (<= 60 ms: {_verdict(w50 <= 0.060)}), p90 {_ms(w90)} "
        f"(<= 150 ms: {_verdict(w90 <= 0.150)})"
    )
    for m, label in arm_peers:
        solved = [i for i in range(len(whole.lengths)) if np.isfinite(m.best(i))]
        missed = [i for i in solved if not np.isfinite(whole.median_length(i))]
        longer = [
            i
            for i in solved
            if np.isfinite(whole.median_length(i)) and max(whole.lengths[i]) > m.best(i)
        ]
        ratios = [
            m.best(i) / whole.median_length(i)
            for i in solved
            if np.isfinite(whole.median_length(i))
        ]
        out.append(
            f"- whole arm vs {label}: it solves {len(solved)} scenes; `default` plans all of "
            f"them but {len(missed)} ({_verdict(not missed)}); longer than its best run on "
            f"{len(longer)} ({_verdict(not longer)}); its length / ours: median "
            f"{_pct(ratios, 50):.3f}, min {min(ratios, default=float('nan')):.3f}; median time "
            f"{_ms(_pct(m.times, 50))}"
        )
    return out


def _verdict(ok: bool) -> str:
    return "met" if ok else "MISSED"


def _ms(seconds: float) -> str:
    return f"{1e3 * seconds:.1f} ms" if seconds < 1 else f"{seconds:.2f} s"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--quick", action="store_true", help="6 scenes, fewer runs")
    parser.add_argument("--scene-seed", type=int, default=SCENE_SEED)
    parser.add_argument("--seed", type=int, default=1, help="OMPL's global seed (default 1)")
    parser.add_argument("--no-ompl", action="store_true", help="skip the OMPL rows")
    args = parser.parse_args(argv)
    t_start = time.perf_counter()
    family = scenes(args.scene_seed)
    if args.quick:
        family = family[:4] + family[-2:]
    tool_seeds = range(2 if args.quick else 5)
    arm_seeds = range(1 if args.quick else 3)
    runs = 1 if args.quick else 3
    arm = ArmModel()
    ompl = not args.no_ompl
    if ompl:
        try:
            from bench import ompl_peers

            ompl_peers.quiet()
            ompl_peers.seed(args.seed)
        except ImportError as err:
            print(f"OMPL not installed ({err}): `make bench` installs it", file=sys.stderr)
            ompl = False

    def step(what: str, fn: Callable[[], object]) -> None:
        t0 = time.perf_counter()
        fn()
        print(f"  {what}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)

    tool = Method("`default`")
    whole = Method("`default`, whole arm")
    paper = Method("`paper`")
    print(f"{len(family)} scenes (scene seed {args.scene_seed})", file=sys.stderr, flush=True)
    step(
        "default", lambda: run_planner(tool, arm, family, "default", whole=False, seeds=tool_seeds)
    )
    arm_plans: list[list[Plan | None]] = []
    step(
        "default, whole arm",
        lambda: arm_plans.extend(
            run_planner(whole, arm, family, "default", whole=True, seeds=arm_seeds)
        ),
    )
    step("paper", lambda: run_planner(paper, arm, family, "paper", whole=False, seeds=(0,)))
    peers: list[tuple[Method, str]] = []
    arm_peers: list[tuple[Method, str]] = []
    if ompl:
        for budget in (0.05, 0.5):
            m = Method(f"OMPL AORRTC {budget:g} s")
            step(m.name, functools.partial(run_tool_peer, m, arm, family, "AORRTC", budget, runs))
            peers.append((m, m.name))
        for name, budget, simplify, label in (
            ("AORRTC", 0.5, False, "OMPL AORRTC 0.5 s, joint space, whole arm"),
            ("RRTConnect", 0.5, True, "OMPL RRTConnect + simplify, joint space, whole arm"),
        ):
            m = Method(label)
            step(
                label,
                functools.partial(
                    run_arm_peer, m, arm, family, arm_plans, name, budget, simplify, runs
                ),
            )
            arm_peers.append((m, label))
    bound: list[float] = []

    def bounds() -> None:
        for i, scene in enumerate(family):
            starts = [p for m, _ in [(tool, ""), (paper, ""), *peers] for p in m.polylines[i]]
            lb = shortest_path(
                scene.start_cm,
                scene.goal_cm,
                scene.obstacles.centers_cm,
                scene.obstacles.radii_cm,
                starts=starts,
            )
            bound.append(lb.length_cm)

    step("best known paths", bounds)
    print(f"## The planner on {len(family)} unseen scenes (margin 0)\n")
    rows = [(tool, "`default`"), (whole, "`default`, whole arm (loose bound)"), (paper, "`paper`")]
    print("\n".join(table(rows + peers + arm_peers, bound)))
    print()
    print("\n".join(verdicts(tool, whole, peers, arm_peers, bound)))
    print(f"\nTotal {load_note(time.perf_counter() - t_start)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
