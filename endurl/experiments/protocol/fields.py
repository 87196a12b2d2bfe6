"""The value types and field errors shared by the evaluation request (:mod:`.request`) and the
sweep schema (:mod:`endurl.experiments.sweeps.schema`), which builds requests from its grids.

Every model is :class:`Strict` (unknown keys refused, strict types, frozen); a cross-field check
raises :class:`FieldError` with the path of the field at fault, and :func:`validation_errors`
turns a pydantic error into one line per problem, each naming its field.
"""
from __future__ import annotations

import typing
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError

from endurl.rl.options import field_path as _dotted_path
from endurl.sim.networks import JAM_DENSITY_VEH_PER_KM, NETWORKS, penetration_problem

EnvName = Literal[NETWORKS]


class FieldError(ValueError):
    """A cross-field error raised from a model validator, with the path of the field at fault."""

    def __init__(self, loc: tuple, message: str) -> None:
        super().__init__(message)
        self.loc = loc
        self.message = message


# -- value checks (messages name the quantity; the field path is added by validation_errors) --
def _density(value: float) -> float:
    if not value > 0:
        raise ValueError(f"density must be positive, got {value}")
    if value >= JAM_DENSITY_VEH_PER_KM:
        raise ValueError(f"density {value:g} veh/km is at or above the jam density "
                         f"{JAM_DENSITY_VEH_PER_KM:g} veh/km (docs/method.md §1.1)")
    return float(value)


def _share(value: float) -> float:
    """An RV penetration, [0, 1) (endurl.sim.networks.penetration_problem)."""
    problem = penetration_problem(value)
    if problem:
        raise ValueError(problem)
    return value


def _penetration(value: float) -> float:
    """A grid's penetration: RVs on the road, (0, 1)."""
    problem = penetration_problem(value, need_rvs=True)
    if problem:
        raise ValueError(problem)
    return float(value)


def _unique(values: list) -> list:
    dup = sorted({v for v in values if values.count(v) > 1}, key=str)
    if dup:
        raise ValueError(f"duplicate entries {dup}")
    return values


Density = Annotated[float, AfterValidator(_density)]
Inflow = Annotated[float, Field(gt=0, le=10000, description="veh/h")]
Share = Annotated[float, AfterValidator(_share)]  # an evaluation's RV share (0: the IDM baseline)
Penetration = Annotated[float, AfterValidator(_penetration)]  # a sweep grid's (RVs on the road)
Seed = Annotated[int, Field(ge=0, lt=2**31)]
Seeds = Annotated[list[Seed], Field(min_length=1), AfterValidator(_unique)]


STRICT = ConfigDict(extra="forbid", strict=True, frozen=True)


class Strict(BaseModel):
    model_config = STRICT


# -- errors as lines ----------------------------------------------------------------------------
def field_path(loc: tuple) -> str:
    """``('stages', 'evaluate', 'penetrations', 1)`` → ``stages.evaluate.penetrations[1]``."""
    return _dotted_path(loc) or "(top level)"


def _model_at(loc: tuple, root: type[BaseModel] | None) -> type[BaseModel] | None:
    """The model class that holds the last key of ``loc`` (for listing the allowed keys)."""
    model = root
    for part in loc[:-1]:
        if model is None or isinstance(part, int) or part not in model.model_fields:
            return None
        model = _find_model(model.model_fields[part].annotation)
    return model


def _find_model(annotation) -> type[BaseModel] | None:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        found = _find_model(arg)
        if found is not None:
            return found
    return None


def _describe(err: dict, root: type[BaseModel] | None) -> str:
    loc = tuple(err["loc"])
    kind = err["type"]
    if kind == "extra_forbidden":
        model = _model_at(loc, root)
        allowed = f" (allowed: {', '.join(model.model_fields)})" if model is not None else ""
        return f"{field_path(loc)}: unknown key{allowed}"
    if kind == "missing":
        return f"{field_path(loc)}: required key is missing"
    ctx_error = err.get("ctx", {}).get("error")
    if isinstance(ctx_error, FieldError):
        return f"{field_path(ctx_error.loc)}: {ctx_error.message}"
    msg = err["msg"].removeprefix("Value error, ")
    if kind.endswith("_type") or kind.startswith(("literal", "greater", "less", "string_pattern", "too_")):
        msg = f"{msg} (got {err.get('input')!r})"
    return f"{field_path(loc)}: {msg}"


def validation_errors(exc: ValidationError, root: type[BaseModel] | None = None) -> list[str]:
    """One line per problem, each naming the field by its path from ``root`` (the model validated)."""
    # a value inside a union (e.g. `ring: null | {...}`) reports once per branch; keep one
    seen, out = set(), []
    for err in exc.errors():
        line = _describe(err, root)
        key = line.split(":", 1)[0]
        if key not in seen:
            seen.add(key)
            out.append(line)
    return out
