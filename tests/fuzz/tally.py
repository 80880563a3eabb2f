"""Counts of the fuzz suites, by what was fuzzed, printed at the end of the run."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass


@dataclass
class Tally:
    tried: int = 0
    correct: int = 0  # answered within its time with the right code, or parsed without raising
    motions: int = 0  # examples after which the fake robot had moved (must stay 0)
    slowest_s: float = 0.0
    bytes_fed: int = 0

    def add(self, correct: bool, seconds: float = 0.0, moved: bool = False, size: int = 0) -> None:
        self.tried += 1
        self.correct += correct
        self.motions += moved
        self.slowest_s = max(self.slowest_s, seconds)
        self.bytes_fed += size


API: defaultdict[str, Tally] = defaultdict(Tally)  # by key
SERIAL: defaultdict[str, Tally] = defaultdict(Tally)  # by parser
RECORD_MOTIONS: list[int] = []  # RUN / HARDHOME / MOVE lines the fake robot received while fuzzed
STALL_RETRIES: list[str] = []  # requests sent again after the fake robot itself had stalled
MEGABYTES: defaultdict[str, list[int]] = defaultdict(list)  # sizes sent, by kind of payload


def table() -> list[str]:
    out: list[str] = []
    if API:
        total = Tally()
        out += [
            "| key | tried | answered correctly | motions caused | slowest answer |",
            "|---|---:|---:|---:|---:|",
        ]
        for key in sorted(API):
            t = API[key]
            out.append(
                f"| `{key}` | {t.tried} | {t.correct} | {t.motions} | {t.slowest_s * 1e3:.0f} ms |"
            )
            total.tried += t.tried
            total.correct += t.correct
            total.motions += t.motions
            total.slowest_s = max(total.slowest_s, t.slowest_s)
        moved = sum(RECORD_MOTIONS)
        out.append(
            f"| all | {total.tried} | {total.correct} | {total.motions} (the fake robot's "
            f"record: {moved} motion commands) | {total.slowest_s * 1e3:.0f} ms |"
        )
        if STALL_RETRIES:
            out.append(
                f"({len(STALL_RETRIES)} sent again after the fake robot itself had stalled "
                f"and the daemon rightly said link_down: {'; '.join(STALL_RETRIES)[:300]})"
            )
        if MEGABYTES:
            kinds = [
                f"{kind} {len(n)} ({min(n) / 2**20:.2f}-{max(n) / 2**20:.2f} MiB)"
                for kind, n in sorted(MEGABYTES.items())
            ]
            out.append(f"megabyte payloads sent: {'; '.join(kinds)}")
        out.append("")
    if SERIAL:
        out += [
            "| serial parser | inputs tried | parsed without raising | bytes |",
            "|---|---:|---:|---:|",
        ]
        for name in sorted(SERIAL):
            t = SERIAL[name]
            out.append(f"| {name} | {t.tried} | {t.correct} | {t.bytes_fed} |")
    return out
