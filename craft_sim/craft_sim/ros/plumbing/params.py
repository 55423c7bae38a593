"""One ROS parameter per field of a node's config dataclass.

A config dataclass lists each parameter once: its type (int, float, bool, str or
tuple[str, ...]), its default, ``metadata={"description": ...}`` and, in
``__post_init__``, its checks (ValueError naming the parameter). ``declare_config``
declares them on a node (with descriptions, so that ``ros2 param describe`` shows them)
and builds the config from their values; ``ConfigUpdater`` is an on-set-parameters
callback that refuses a change the dataclass refuses, with its message as the reason. A
start-up-only field (``param(..., read_only=True)``, the one spelling) is declared with
``read_only`` in its ParameterDescriptor (``ros2 param describe`` shows it), so that rclpy
refuses a change at run time ("Trying to set a read-only parameter") instead of a node
accepting and ignoring it.

An integer for a float field is taken as that float, on the command line
(``-p service_timeout:=3``) and at run time (a pre-set callback turns it into a DOUBLE before
rclpy checks the type), as ``ros2 param set NODE service_timeout 3`` users expect.

Run-time changes follow rclpy's two services: ``set_parameters`` sets the parameters of a
request one at a time, in order, each checked against the config as the ones before it
left it, with one result each (the standard ROS 2 semantics: a refused one does not undo
the others); ``set_parameters_atomically`` checks them all together, as one new config,
and sets all or none (use it for values that are only valid together, e.g. min_tasks and
max_tasks).

Every value is also checked here, at start-up and on set, after the dataclass's own checks,
against the bounds that hold for every field of its type (``check_bounds``): a float must be
finite and within +-``FLOAT_LIMIT`` (every float parameter is seconds or a fraction; an
infinite or huge one overflows the int64 nanoseconds of a timer), an integer within
[0, ``INT_LIMIT``] (the range of the uint32 message fields they fill: max_steps the
step_limit of ResetEpisode, k the Waypoint's k...). A value out of them is refused with a
message naming the parameter.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException, ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter

from ...text import clipped, quoted

C = TypeVar("C")

_TYPES = {
    int: Parameter.Type.INTEGER,
    float: Parameter.Type.DOUBLE,
    bool: Parameter.Type.BOOL,
    str: Parameter.Type.STRING,
    tuple[str, ...]: Parameter.Type.STRING_ARRAY,
}


FLOAT_LIMIT = 86400.0  # s (one day): the largest float parameter value, either sign
INT_LIMIT = 2**32 - 1  # the largest integer parameter value: that of a uint32 field
STR_LIMIT = 4096  # characters of a string parameter (a name, a frame id, a path)


class ConfigError(ValueError):
    """A parameter value the node refuses (the message names the parameter)."""


def check_bounds(name: str, value: Any) -> None:
    """ValueError naming the parameter when `value` is out of the bounds of every parameter
    of its type: a float finite and within +-FLOAT_LIMIT, an integer within [0, INT_LIMIT]."""
    if isinstance(value, bool):
        return
    if isinstance(value, float) and not (math.isfinite(value)
                                         and abs(value) <= FLOAT_LIMIT):
        raise ValueError(f"parameter {name} must be finite and within +-{FLOAT_LIMIT:g} "
                         f"(seconds or a fraction), got {value!r}")
    if isinstance(value, int) and not 0 <= value <= INT_LIMIT:
        raise ValueError(f"parameter {name} must be in [0, {INT_LIMIT}] (the range of the "
                         f"uint32 message fields parameters fill), got {value}")
    if isinstance(value, str) and len(value) > STR_LIMIT:
        raise ValueError(f"parameter {name} must be at most {STR_LIMIT} characters (a name "
                         f"or a path), got {quoted(value)}")


def param(default: Any, description: str, read_only: bool = False) -> Any:
    """A config dataclass field that is a ROS parameter. read_only: used at start-up only,
    so a change at run time is refused (instead of accepted and ignored)."""
    return dataclasses.field(default=default, metadata={"description": description,
                                                        "read_only": read_only})


def _read_only(f: dataclasses.Field) -> bool:
    return bool(f.metadata.get("read_only", False))


def _field_types(cls: type) -> dict[str, Parameter.Type]:
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        if t not in _TYPES:
            raise TypeError(f"{cls.__name__}.{f.name}: unsupported parameter type {t}")
        out[f.name] = _TYPES[t]
    return out


def _to_field(value: Any, ptype: Parameter.Type) -> Any:
    if ptype == Parameter.Type.STRING_ARRAY:
        return tuple(value)
    return value


def _as_double(p: Parameter) -> Parameter:
    return Parameter(p.name, Parameter.Type.DOUBLE, float(p.value))


def given_value(node: Node, name: str) -> Any | None:
    """The value given for a parameter on the command line (``-p name:=value``), before
    the parameter is declared (to make another parameter's default from it); None when
    none was given."""
    overrides = getattr(node, "_parameter_overrides", None)  # rclpy keeps them there
    if not isinstance(overrides, dict) or name not in overrides:
        return None
    return overrides[name].value


def declare_config(node: Node, cls: type[C], defaults: Mapping[str, Any] | None = None
                   ) -> C:
    """Declare one parameter per field of `cls` and return the config they give.
    defaults: this node's defaults of some fields, in place of the dataclass's (a default
    that follows another parameter; the command line still wins). ConfigError when a value
    has the wrong type or the dataclass refuses it."""
    types = _field_types(cls)
    defaults = dict(defaults or {})
    unknown = sorted(set(defaults) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise TypeError(f"{cls.__name__}: defaults for no field: {unknown}")
    values = {}
    # The command line's values (rclpy keeps them in this dict until a parameter is
    # declared): an integer given for a float field is that float.
    overrides = getattr(node, "_parameter_overrides", None)
    for f in dataclasses.fields(cls):
        ptype = types[f.name]
        default = defaults.get(f.name, f.default)
        if (ptype == Parameter.Type.DOUBLE and isinstance(overrides, dict)
                and f.name in overrides
                and overrides[f.name].type_ == Parameter.Type.INTEGER):
            overrides[f.name] = _as_double(overrides[f.name])
        desc = ParameterDescriptor(name=f.name, type=int(ptype),
                                   description=f.metadata.get("description", "")
                                   + (" (start-up only)" if _read_only(f) else ""))
        try:
            if ptype == Parameter.Type.STRING_ARRAY:
                # An empty list has no element type: declare the type, then set the default.
                node.declare_parameter(f.name, ptype, desc)
                try:
                    value = node.get_parameter(f.name).value
                except ParameterUninitializedException:
                    value = list(default)
                    node.set_parameters([Parameter(f.name, ptype, value)])
            else:
                value = node.declare_parameter(f.name, default, desc).value
            if _read_only(f):
                # Read-only from now on (set after the default: a read-only parameter cannot
                # be set at all once declared).
                node.set_descriptor(f.name, ParameterDescriptor(
                    name=f.name, type=int(ptype), description=desc.description,
                    read_only=True))
        except ParameterException as e:
            raise ConfigError(f"parameter {f.name} ({ptype.name.lower()}, "
                              f"{desc.description}): {e}") from None
        values[f.name] = _to_field(value, ptype)
    try:
        config = cls(**values)  # the field's own checks first (their messages are finer)
        for name, value in values.items():
            check_bounds(name, value)
        return config
    except ValueError as e:
        raise ConfigError(str(e)) from None


class ConfigUpdater:
    """An on-set-parameters callback: builds the config the new values would give; refuses
    (successful=False, the dataclass's message as the reason) or accepts and calls
    `apply(new_config)` once the values are set (from a post-set callback)."""

    def __init__(self, node: Node, cls: type[C], get: Callable[[], C],
                 apply: Callable[[C], None]) -> None:
        self.node, self.cls, self.get, self.apply = node, cls, get, apply
        self.types = _field_types(cls)
        node.add_pre_set_parameters_callback(self._pre_set)
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._post_set)
        self._pending: C | None = None

    def _pre_set(self, params: list[Parameter]) -> list[Parameter]:
        """An integer for a float field becomes that float (before rclpy checks types)."""
        return [_as_double(p) if self.types.get(p.name) == Parameter.Type.DOUBLE
                and p.type_ == Parameter.Type.INTEGER else p for p in params]

    def _on_set(self, params: list[Parameter]) -> SetParametersResult:
        current = dataclasses.asdict(self.get())
        changes = {}
        for p in params:
            if p.name not in self.types:
                continue  # e.g. use_sim_time
            if p.type_ != self.types[p.name]:
                return SetParametersResult(successful=False, reason=(
                    f"parameter {p.name} must be of type {self.types[p.name].name}, "
                    f"got {p.type_.name}"))
            value = _to_field(p.value, self.types[p.name])
            changes[p.name] = value
        if not changes:
            return SetParametersResult(successful=True)
        try:
            new = self.cls(**{**current, **changes})
            for name, value in changes.items():
                check_bounds(name, value)
        except ValueError as e:
            reason = clipped(str(e))  # a refusal never echoes a huge input back
            self.node.get_logger().warning(f"refused parameter change: {reason}")
            return SetParametersResult(successful=False, reason=reason)
        self._pending = new
        return SetParametersResult(successful=True)

    def _post_set(self, params: list[Parameter]) -> None:
        new, self._pending = self._pending, None
        if new is not None:
            self.apply(new)
