"""The planner's presets, by name: `default` (planner.presets.default) and `paper`
(planner.presets.paper). Imports nothing else, so the wire schema can name them."""

from __future__ import annotations

from typing import Literal, get_args

Preset = Literal["default", "paper"]
PRESETS: tuple[Preset, ...] = get_args(Preset)
