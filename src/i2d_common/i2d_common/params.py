"""Declare a node's parameters from a config dataclass, with descriptors and ranges.

Each parameter spec names the dataclass field, a description and an optional (min, max) range.
``declare_from_spec`` declares them with ``ParameterDescriptor``s; ``config_from_node`` builds the
dataclass from the current values; ``validate_update`` checks a proposed update against the ranges
(used in ``add_on_set_parameters_callback``).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Sequence


@dataclass(frozen=True)
class ParamSpec:
    name: str
    description: str
    range: tuple[float, float] | None = None
    read_only: bool = False


def _descriptor(spec: ParamSpec, value: Any):
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    desc = ParameterDescriptor(description=spec.description, read_only=spec.read_only)
    if spec.range is not None:
        lo, hi = spec.range
        if isinstance(value, bool):
            pass
        elif isinstance(value, int):
            desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
        elif isinstance(value, float):
            desc.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    return desc


def declare_from_spec(node, config, specs: Sequence[ParamSpec], prefix: str = '') -> None:
    for spec in specs:
        value = getattr(config, spec.name)
        node.declare_parameter(prefix + spec.name, value, _descriptor(spec, value))


def config_from_node(node, config_cls, specs: Sequence[ParamSpec], base=None, prefix: str = ''):
    base = config_cls() if base is None else base
    values = {}
    for spec in specs:
        default = getattr(base, spec.name)
        value = node.get_parameter(prefix + spec.name).value
        values[spec.name] = type(default)(value) if isinstance(default, (int, float)) and not isinstance(default, bool) else value
    return dataclasses.replace(base, **values)


def validate_update(params, specs: Sequence[ParamSpec], prefix: str = '') -> str | None:
    """Return a reason string if any parameter in ``params`` is out of its range, else None."""
    by_name = {prefix + s.name: s for s in specs}
    for p in params:
        spec = by_name.get(p.name)
        if spec is None or spec.range is None:
            continue
        v = p.value
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            lo, hi = spec.range
            if not lo <= v <= hi:
                return f'{p.name}={v} is outside [{lo}, {hi}]'
    return None


def declare(node, spec: ParamSpec, default: Any):
    """Declare one parameter with its descriptor (description, range) and return its value."""
    node.declare_parameter(spec.name, default, _descriptor(spec, default))
    return node.get_parameter(spec.name).value
