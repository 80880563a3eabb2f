"""Hypothesis's profiles for this suite, and the settings each property test is given.

"ci" (the default; `make test`, `make check`, CI): the same examples on every run
(derandomize) and no example database, so the verdict is about the code, not the draw nor a
file an earlier run left behind. "explore" (`make fuzz`, or HYPOTHESIS_PROFILE=explore):
new random examples each run, EXPLORE_SCALE times each test's count, and the database in
.hypothesis/, so a failure found once is replayed first the next time.

Every property test takes its settings from `fitted`: its own example count, and no
deadline. A deadline times single examples on the wall clock; on a shared 2-core machine a
neighbour's load stalls even a microsecond function past any fixed bound now and then, and
what these tests prove is not time (pytest-timeout bounds each test as a whole; the tests
about time assert it themselves).
"""

from __future__ import annotations

import os
from typing import Any

from hypothesis import settings

EXPLORE_SCALE = 10
PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("explore", derandomize=False, print_blob=True)
settings.load_profile(PROFILE)


def fitted(max_examples: int, **more: Any) -> settings:
    """`max_examples` under "ci", EXPLORE_SCALE times it under "explore"; no deadline."""
    scale = EXPLORE_SCALE if PROFILE == "explore" else 1
    return settings(max_examples=max_examples * scale, deadline=None, **more)
