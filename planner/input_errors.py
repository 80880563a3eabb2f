"""The one reading of a pydantic ValidationError that every refusal of bad input is worded
from: a scene file, a setting, a request on the wire, a command-line flag.

Each caller words the line in its own terms (a key of a file, a field of a request, a flag),
but they agree on which error is said (an unknown key before the "missing" it causes, the
first otherwise), what its message is and which known key a misspelt one was meant to be.
It lives at the bottom of the tree so that the planner's scene files can use it too."""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from typing import Any, get_args

from pydantic import BaseModel, ValidationError


@dataclass(frozen=True)
class InputProblem:
    """The error to tell: where (`loc`, as pydantic gives it), pydantic's `kind`, the
    `message` without pydantic's prefixes, the `value` given, how many errors there were in
    all, and for an unknown key the keys known in its place and the likeliest of them."""

    loc: tuple[int | str, ...]
    kind: str
    message: str
    value: Any
    count: int
    known: tuple[str, ...] = ()
    guess: str | None = None

    @property
    def path(self) -> str:
        """`loc` as dotted text, e.g. `options.speed_scale` or `obstacles.1.center_cm`."""
        return ".".join(str(p) for p in self.loc)

    @property
    def more(self) -> str:
        """' (and N more)' when there were other errors, else ''."""
        return f" (and {self.count - 1} more)" if self.count > 1 else ""


def first_problem(err: ValidationError, model: type[BaseModel] | None = None) -> InputProblem:
    """The problem to say of `err`: a misspelt key shows as unknown ('centre_cm') and as
    missing ('center_cm'), so an unknown key comes first. With `model` (the model that was
    validated), an unknown key comes with the keys known there and a guess."""
    errors = err.errors()
    unknown = [e for e in errors if e["type"] == "extra_forbidden"]
    e = unknown[0] if unknown else errors[0]
    loc = tuple(e["loc"])
    known: tuple[str, ...] = ()
    guess = None
    if e["type"] == "extra_forbidden" and model is not None and loc:
        known = tuple(keys_at(model, loc[:-1]))
        close = difflib.get_close_matches(str(loc[-1]), known, n=1, cutoff=0.6)
        guess = close[0] if close else None
    message = e["msg"].removeprefix("Value error, ")
    return InputProblem(loc, e["type"], message, e.get("input"), len(errors), known, guess)


def keys_at(model: type[BaseModel], loc: tuple[int | str, ...]) -> list[str]:
    """The keys `model` takes at `loc` (list indices skipped), [] where it takes no table."""
    for part in loc:
        if isinstance(part, int):
            continue
        field = model.model_fields.get(str(part))
        inner = _model_of(field.annotation) if field is not None else None
        if inner is None:
            return []
        model = inner
    return list(model.model_fields)


def _model_of(annotation: Any) -> type[BaseModel] | None:
    """The model inside an annotation: `M`, `M | None`, `list[M]`, `tuple[M, ...]`."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in get_args(annotation):
        found = _model_of(arg)
        if found is not None:
            return found
    return None
