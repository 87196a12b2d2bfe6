"""Reading a sweep file (docs/sweeps.md): :func:`load_sweep` reads the YAML with
``yaml.safe_load`` semantics plus a duplicate-key check and validates it
(:class:`endurl.experiments.sweeps.schema.Sweep`); every problem is one line naming the field
(:class:`endurl.experiments.sweeps.schema.SweepError`)."""
from __future__ import annotations

from pathlib import Path

import yaml
from pydantic import ValidationError

from endurl.experiments.protocol.fields import validation_errors
from endurl.experiments.sweeps.schema import Sweep, SweepError


class _UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that rejects a key given twice in one mapping (YAML keeps the last)."""


def _construct_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: set = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark)
        seen.add(key)
    return yaml.SafeLoader.construct_mapping(loader, node, deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def parse_sweep(data: object, source: str = "<sweep>") -> Sweep:
    """Validate already loaded YAML data; raises :class:`SweepError` (one line)."""
    if not isinstance(data, dict):
        raise SweepError(f"{source}: a sweep file must be a mapping of keys (name, stages, ...), "
                         f"got {type(data).__name__}")
    try:
        return Sweep.model_validate(data)
    except ValidationError as e:
        raise SweepError(f"{source}: " + "; ".join(validation_errors(e, Sweep))) from None


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file; raises :class:`SweepError` with one line naming the field."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise SweepError(f"{path}: cannot read the sweep file ({e.strerror})") from None
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None) or getattr(e, "context_mark", None)
        where = f" line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise SweepError(f"{path}:{where}: invalid YAML: {problem}") from None
    return parse_sweep(data, str(path))
