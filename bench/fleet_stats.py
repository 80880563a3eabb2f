"""What bench/fleet.py prints, from what it sampled: pure (no clock, no process, no I/O).

An arm's cost is its three processes together: its daemon, the daemon's planner worker, its
fake robot (a fake robot process shared by N arms: an N-th of its CPU and PSS; its RSS is
not divisible, so an arm's RSS leaves it out, and bench/fleet.py prints it whole).
RSS counts every page each process maps; PSS splits each shared page among the
processes that map it (the daemons, their workers and the fake robots all map the same
interpreter and libraries), so PSS is what one more arm adds to the machine's memory.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Sample:
    """One `state` as the observer got it."""

    seq: int
    stamp_s: float  # the daemon's publish stamp (wall clock)
    arrival_s: float  # the observer's monotonic clock when it arrived


@dataclass(frozen=True)
class ArmCost:
    """One arm over one window: CPU seconds of each of its processes, memory at its end."""

    daemon_cpu_s: float
    worker_cpu_s: float
    fake_cpu_s: float
    daemon_rss_mib: float = 0.0
    worker_rss_mib: float = 0.0
    fake_rss_mib: float = 0.0
    daemon_pss_mib: float = 0.0
    worker_pss_mib: float = 0.0
    fake_pss_mib: float = 0.0

    @property
    def cpu_s(self) -> float:
        return self.daemon_cpu_s + self.worker_cpu_s + self.fake_cpu_s

    @property
    def pss_mib(self) -> float:
        return self.daemon_pss_mib + self.worker_pss_mib + self.fake_pss_mib


@dataclass(frozen=True)
class Timing:
    rate_hz_min: float
    rate_hz_mean: float
    seq_gaps: int
    stamp_jitter_p99_ms: float
    arrival_jitter_p99_ms: float


def timing(arms: Sequence[Sequence[Sample]], window_s: float, period_s: float) -> Timing:
    """Rate, seq gaps and jitter (|interval - period| of consecutive seqs) over all arms."""
    rates, gaps, stamp_j, arrival_j = [], 0, [], []
    for samples in arms:
        rates.append(len(samples) / window_s)
        ordered = sorted(samples, key=lambda s: s.seq)
        for a, b in itertools.pairwise(ordered):
            if b.seq != a.seq + 1:
                gaps += b.seq - a.seq - 1
                continue
            stamp_j.append(abs(b.stamp_s - a.stamp_s - period_s))
            arrival_j.append(abs(b.arrival_s - a.arrival_s - period_s))
    return Timing(
        rate_hz_min=min(rates, default=0.0),
        rate_hz_mean=float(np.mean(rates)) if rates else 0.0,
        seq_gaps=gaps,
        stamp_jitter_p99_ms=_p99_ms(stamp_j),
        arrival_jitter_p99_ms=_p99_ms(arrival_j),
    )


def _p99_ms(values: list[float]) -> float:
    return float(np.percentile(values, 99)) * 1000 if values else float("nan")


def mean_cost(costs: Sequence[ArmCost]) -> ArmCost:
    """The mean arm."""
    fields = ArmCost.__dataclass_fields__
    return ArmCost(**{f: float(np.mean([getattr(c, f) for c in costs])) for f in fields})


def slope(arms: Sequence[int], total: Sequence[float]) -> float:
    """The least-squares cost of one more arm (total over arms against their number)."""
    if len(set(arms)) < 2:
        return float("nan")
    return float(np.polyfit(np.asarray(arms, float), np.asarray(total, float), 1)[0])
