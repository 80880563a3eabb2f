"""Whether the running Python's environment holds exactly what a lock file pins.

    python requirements/check_venv.py LOCK           # every difference; exit 1 if any
    python requirements/check_venv.py --sync LOCK    # first uninstall what the lock lacks
    python requirements/check_venv.py --diff LOCK    # the differences only (newer, older)

The project itself (installed editable from the work tree) is not in the lock and is left
out. The lock says which Python it was made for; another minor version is a difference too.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path

PROJECT = "labvolt"
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)")
MADE_WITH = re.compile(r"with Python (\d+)\.(\d+)")


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def pinned(lock: Path) -> tuple[dict[str, str], tuple[int, int] | None]:
    pins: dict[str, str] = {}
    python = None
    for line in lock.read_text().splitlines():
        if m := MADE_WITH.search(line):
            python = (int(m[1]), int(m[2]))
        if m := PIN.match(line):
            pins[canonical(m[1])] = m[2]
    return pins, python


def installed() -> dict[str, str]:
    out = {}
    for dist in metadata.distributions():
        name = dist.metadata["Name"]
        if name and canonical(name) != PROJECT:
            out[canonical(name)] = dist.version
    return out


def differences(pins: dict[str, str], have: dict[str, str]) -> list[str]:
    out = []
    for name in sorted(pins.keys() | have.keys()):
        want, got = pins.get(name), have.get(name)
        if want != got:
            out.append(f"{name}: lock {want or '-'}, installed {got or '-'}")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("lock", type=Path)
    ap.add_argument("--sync", action="store_true", help="uninstall what the lock does not pin")
    ap.add_argument("--diff", action="store_true", help="only print the differences")
    args = ap.parse_args()
    pins, python = pinned(args.lock)
    if args.sync:
        extra = sorted(installed().keys() - pins.keys())
        if extra:
            print(f"not in {args.lock}, uninstalled: {' '.join(extra)}")
            pip = [sys.executable, "-m", "pip", "uninstall", "-q", "-y"]
            subprocess.run([*pip, *extra], check=True)
    diff = differences(pins, installed())
    here = sys.version_info[:2]
    if python is not None and here != python:
        diff.insert(0, f"python: lock {python[0]}.{python[1]}, running {here[0]}.{here[1]}")
    for line in diff:
        print(line)
    if args.diff:
        return 0
    if diff:
        print(f"{sys.prefix} differs from {args.lock}", file=sys.stderr)
        return 1
    print(f"{sys.prefix}: {len(pins)} packages, each at the version {args.lock} pins")
    return 0


if __name__ == "__main__":
    sys.exit(main())
