"""The workspace bound: how far from the arm's base a number of a scene may lie.

One definition for scene files (planner/scene.py) and the wire's `cmd/scene`
(daemon/wire/schema.py). The arm reaches about 115 cm from its base; a room of 10 m either
way holds every obstacle that matters to it, and keeps every distance computed from a scene
(and its square) finite, where a centre or diameter of 1e308 overflowed. A coordinate lies
within [-WORKSPACE_CM, WORKSPACE_CM], a diameter within (0, 2 * WORKSPACE_CM].

It imports nothing but pydantic: the wire, which any program may use with pydantic alone,
takes its bound from here.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

WORKSPACE_CM = 1000.0

CoordinateCm = Annotated[float, Field(ge=-WORKSPACE_CM, le=WORKSPACE_CM, allow_inf_nan=False)]
DiameterCm = Annotated[float, Field(gt=0.0, le=2 * WORKSPACE_CM, allow_inf_nan=False)]
SizeCm = DiameterCm  # an object's size (a cube's edge): bounded as a diameter
LengthCm = Annotated[float, Field(ge=0.0, le=WORKSPACE_CM, allow_inf_nan=False)]
