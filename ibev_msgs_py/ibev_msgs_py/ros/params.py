"""Node parameters from frozen dataclasses: fields with ROS descriptors, declared and
validated in one call."""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, Optional, Sequence

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType)
from rclpy.node import Node


def param(default: Any, description: str, *, lo: Optional[float] = None,
          hi: Optional[float] = None, choices: Optional[Sequence[str]] = None,
          read_only: bool = False) -> Any:
    """A dataclass field that is also a ROS parameter.

    Parameters
    ----------
    default : bool, int, float or str
        Default value; fixes the parameter type.
    description : str
        Shown by ``ros2 param describe``; say the unit and, for assumed values, why.
    lo, hi : float, optional
        Inclusive numeric range (put into the descriptor).
    choices : sequence of str, optional
        Accepted strings (listed in the descriptor's constraints and checked).
    read_only : bool
        Structural values (model, rate, file paths) cannot change at run time.
    """
    meta = {"description": description, "lo": lo, "hi": hi,
            "choices": tuple(choices) if choices else None, "read_only": read_only}
    return dataclasses.field(default=default, metadata={"ros": meta})


def check_choice(name: str, value: str, choices: Sequence[str]) -> None:
    """Raise ``ValueError`` naming the field, the value and the accepted list."""
    if value not in choices:
        raise ValueError(f"{name}: {value!r} is not accepted; accepted: {', '.join(choices)}")


def check_range(name: str, value: float, lo: Optional[float], hi: Optional[float],
                unit: str = "") -> None:
    """Raise ``ValueError`` if ``value`` is outside ``[lo, hi]`` (or not finite)."""
    v = float(value)
    if v != v or (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ValueError(f"{name}: {value}{unit} is out of range; accepted "
                         f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]{unit}")


def validate_fields(obj: Any) -> None:
    """Check every :func:`param` field's range and choices (call from ``__post_init__``)."""
    for f in dataclasses.fields(obj):
        meta = f.metadata.get("ros")
        if not meta:
            continue
        value = getattr(obj, f.name)
        if meta["choices"]:
            check_choice(f.name, value, meta["choices"])
        if meta["lo"] is not None or meta["hi"] is not None:
            check_range(f.name, value, meta["lo"], meta["hi"])


def _descriptor(name: str, default: Any, meta: Dict[str, Any]) -> ParameterDescriptor:
    desc = ParameterDescriptor(name=name, description=meta["description"],
                               read_only=bool(meta["read_only"]))
    lo, hi = meta["lo"], meta["hi"]
    if isinstance(default, bool):
        desc.type = ParameterType.PARAMETER_BOOL
    elif isinstance(default, int):
        desc.type = ParameterType.PARAMETER_INTEGER
        if lo is not None and hi is not None:
            desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
    elif isinstance(default, float):
        desc.type = ParameterType.PARAMETER_DOUBLE
        desc.dynamic_typing = True  # accept "-p rate_hz:=50" (an INTEGER) for a double
        if lo is not None and hi is not None:
            desc.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                            to_value=float(hi), step=0.0)]
    else:
        desc.type = ParameterType.PARAMETER_STRING
    if meta["choices"]:
        desc.additional_constraints = "one of: " + ", ".join(meta["choices"])
    return desc


def declare_dataclass(node: Node, cls: type) -> Any:
    """Declare every field of dataclass ``cls`` as a parameter of ``node`` and build it.

    A field without :func:`param` metadata is declared with an empty description. A value of
    the wrong type or out of range makes rclpy or ``cls.__post_init__`` raise; the error is
    re-raised as ``ValueError`` naming the node, the field and the value.
    """
    values = {}
    for f in dataclasses.fields(cls):
        meta = f.metadata.get("ros") or {"description": "", "lo": None, "hi": None,
                                         "choices": None, "read_only": False}
        default = f.default
        if default is dataclasses.MISSING:
            raise TypeError(f"{cls.__name__}.{f.name}: parameter fields need a default")
        try:
            p = node.declare_parameter(f.name, default, _descriptor(f.name, default, meta))
        except Exception as exc:  # rclpy: InvalidParameterTypeException, out of range ...
            raise ValueError(f"node {node.get_name()}: parameter {f.name}: {exc}") from None
        value = p.value
        if isinstance(default, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"node {node.get_name()}: parameter {f.name}: {value!r} is "
                                 "not a number")
            value = float(value)
        values[f.name] = value
    try:
        return cls(**values)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"node {node.get_name()}: {exc}") from None
