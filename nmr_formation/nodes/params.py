"""The nodes' parameter framework: parameters declared from their specs, checked at start-up and at every set.

* `declare_parameters`: the specs of `nmr_formation.node_params` (ROS-free: `nmr-formation check` validates a
  run's parameters against them) declared with descriptors (description, range, explicit type); the
  structural ones read-only, the `dynamic` ones (gains, limits, timeouts) writable while the node runs.
* `watch_parameters`: a set is checked like at start-up and applied by the node
  (`ShellNode.prepare_parameters`); a malformed value raises `ConfigError`.
* `parameters_help`: the same specs as an executable's --help.
"""
from __future__ import annotations

import math
import textwrap
from types import SimpleNamespace
from typing import Callable, Sequence

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType,
                                SetParametersResult)
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter

from nmr_formation.core.kinematics import Limits
from nmr_formation.node_params import Param


class ConfigError(ValueError):
    """A parameter value the node cannot run with; `run_node` logs it and exits with status 2."""


TYPE_NAMES = {ParameterType.PARAMETER_BOOL: 'bool', ParameterType.PARAMETER_INTEGER: 'integer',
              ParameterType.PARAMETER_DOUBLE: 'double', ParameterType.PARAMETER_STRING: 'string',
              ParameterType.PARAMETER_DOUBLE_ARRAY: 'double[]', ParameterType.PARAMETER_STRING_ARRAY: 'string[]',
              ParameterType.PARAMETER_INTEGER_ARRAY: 'integer[]', ParameterType.PARAMETER_BOOL_ARRAY: 'bool[]'}


def _constraints(spec: Param) -> list[str]:
    """The constraints that a descriptor has no field for (choices, length)."""
    constraints = []
    if spec.choices:
        constraints.append('one of: ' + ', '.join(map(str, spec.choices)))
    if spec.length is not None:
        constraints.append(f'exactly {spec.length} values')
    return constraints


def _descriptor(spec: Param, ptype: int) -> ParameterDescriptor:
    desc = ParameterDescriptor(description=spec.description, type=ptype, read_only=not spec.dynamic,
                               additional_constraints='; '.join(_constraints(spec)))
    lo = -math.inf if spec.min is None else spec.min
    hi = math.inf if spec.max is None else spec.max
    if ptype == ParameterType.PARAMETER_DOUBLE and (spec.min is not None or spec.max is not None):
        desc.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    if ptype == ParameterType.PARAMETER_INTEGER and (spec.min is not None or spec.max is not None):
        desc.integer_range = [IntegerRange(from_value=int(spec.min if spec.min is not None else -2**63),
                                           to_value=int(spec.max if spec.max is not None else 2**63 - 1),
                                           step=1)]
    return desc


def _as_declared(param: Parameter, ptype: int) -> Parameter:
    """An integer given for a double parameter as that double (integers are exact in doubles): `-p
    v_max:=1`, `initial_pose:=[1,2,0]`, `ros2 param set ... v_max 1`."""
    if ptype == ParameterType.PARAMETER_DOUBLE and param.type_ == Parameter.Type.INTEGER:
        return Parameter(param.name, Parameter.Type.DOUBLE, float(param.value))
    if ptype == ParameterType.PARAMETER_DOUBLE_ARRAY and param.type_ == Parameter.Type.INTEGER_ARRAY:
        return Parameter(param.name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in param.value])
    return param


def _coerce_integer_override(node: Node, name: str, ptype: int) -> None:
    # private: rclpy has no public access to the overrides, and declare_parameter runs no pre-set callback
    overrides = getattr(node, '_parameter_overrides', None)
    if isinstance(overrides, dict) and name in overrides:
        overrides[name] = _as_declared(overrides[name], ptype)


def _plain(value):
    """A parameter value with arrays (rclpy gives array.array or numpy arrays) as lists."""
    return list(value) if isinstance(value, (list, tuple)) or hasattr(value, 'tolist') else value


def check_value(spec: Param, value):
    """`value` of parameter `spec` as the node uses it (arrays as lists); ConfigError if it breaks a
    constraint that the descriptor does not enforce (choices, length, finite doubles).  The range is the
    descriptor's, which rclpy checks at declaration and at every set."""
    value = _plain(value)
    if spec.choices and value not in spec.choices:
        raise ConfigError(f"parameter {spec.name}: {value!r} is not one of "
                          f"{', '.join(map(str, spec.choices))}")
    if spec.length is not None and len(value) != spec.length:
        raise ConfigError(f'parameter {spec.name}: needs exactly {spec.length} values, got {value!r}')
    ptype = spec.ptype
    if ptype == ParameterType.PARAMETER_DOUBLE_ARRAY and not all(math.isfinite(v) for v in value):
        raise ConfigError(f'parameter {spec.name}: values must be finite, got {value!r}')
    if ptype == ParameterType.PARAMETER_DOUBLE and not math.isfinite(value):
        raise ConfigError(f'parameter {spec.name}: must be finite, got {value!r}')
    return value


def declare_parameters(node: Node, specs: Sequence[Param]) -> SimpleNamespace:
    """Declare `specs` on `node` and return their values as attributes (arrays as lists).

    An array parameter with an empty default is declared typed and unset (an empty list would make it a
    byte array); its value here is [].
    """
    values = {}
    for spec in specs:
        ptype = spec.ptype
        _coerce_integer_override(node, spec.name, ptype)
        default = spec.default
        if ptype == ParameterType.PARAMETER_DOUBLE_ARRAY:
            default = [float(v) for v in default]
        if isinstance(default, (list, tuple)) and not default:
            default = Parameter.Type(ptype)
        try:
            value = node.declare_parameter(spec.name, default, _descriptor(spec, ptype)).value
        except ParameterException as exc:
            raise ConfigError(f'parameter {spec.name}: {exc}') from None
        values[spec.name] = [] if value is None else check_value(spec, value)
    return SimpleNamespace(**values)


def watch_parameters(node: Node, specs: Sequence[Param], prepare: Callable) -> None:
    """Let the dynamic parameters of `specs` change while `node` runs.

    A set (the `set_parameters` services, i.e. `ros2 param set`) is checked by rclpy against the descriptor
    (read-only, type, range), then here against the other constraints (`check_value`), then by
    `prepare(p, changed)`: `p` is `node.p` with the new values, `changed` their names; it builds what the
    node will run with (a law refuses gains by raising ValueError or ConfigError, the reason goes back to
    the caller) and returns a `commit()` that puts it in place, called once rclpy has stored the values;
    `node.p` is then the new namespace.  Integers given for doubles are taken (`_as_declared`).  rclpy
    publishes every accepted set on /parameter_events, which `nmr-formation run` records.
    """
    by_name = {s.name: s for s in specs}
    pending: list[Callable[[], None]] = []

    def pre_set(params):
        return [_as_declared(q, by_name[q.name].ptype) if q.name in by_name else q for q in params]

    def on_set(params):
        ours = [q for q in params if q.name in by_name]
        pending.clear()
        if not ours:
            return SetParametersResult(successful=True)
        new = SimpleNamespace(**vars(node.p))
        try:
            for q in ours:
                spec = by_name[q.name]
                if not spec.dynamic:
                    raise ConfigError(f'parameter {q.name} is read-only')
                setattr(new, q.name, check_value(spec, q.value))
            commit = prepare(new, {q.name for q in ours})
        except (ConfigError, ValueError) as exc:
            given = ', '.join(f'{q.name} = {_plain(q.value)!r}' for q in ours)
            node.get_logger().warning(f'refused {given}: {exc}')
            return SetParametersResult(successful=False, reason=str(exc))

        def apply():
            commit()
            node.p = new
            node.get_logger().info('set ' + ', '.join(f'{q.name} = {getattr(new, q.name)!r}' for q in ours))
        pending.append(apply)
        return SetParametersResult(successful=True)

    def post_set(params):
        while pending:
            pending.pop(0)()

    node.add_pre_set_parameters_callback(pre_set)
    node.add_on_set_parameters_callback(on_set)
    node.add_post_set_parameters_callback(post_set)


def _format_default(value) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(_format_default(v) for v in value) + ']' if value else 'unset ([])'
    return f'{value!r}'


HELP_WIDTH = 100


def parameters_help(specs: Sequence[Param]) -> str:
    """The parameter list of an executable's --help: name, type, default, constraints, writable or
    read-only, description; from the specs the node declares."""
    lines = textwrap.wrap('parameters (give them after --ros-args: -p NAME:=VALUE, or --params-file FILE; '
                          'the writable ones can also be set while the node runs, e.g. `ros2 param set '
                          '/<ns>/<node> NAME VALUE`, checked against the same constraints):', HELP_WIDTH)
    for spec in specs:
        ptype = spec.ptype
        facts = [TYPE_NAMES.get(ptype, str(ptype)), f'default {_format_default(spec.default)}']
        if spec.min is not None and spec.max is not None:
            facts.append(f'in [{spec.min:g}, {spec.max:g}]')
        elif spec.min is not None:
            facts.append(f'>= {spec.min:g}')
        elif spec.max is not None:
            facts.append(f'<= {spec.max:g}')
        facts += _constraints(spec)
        facts.append('writable' if spec.dynamic else 'read-only')
        lines.append(f'  {spec.name}  ({"; ".join(facts)})')
        lines += textwrap.wrap(spec.description, HELP_WIDTH, initial_indent=' ' * 6, subsequent_indent=' ' * 6)
    lines.append("  and rclpy's own use_sim_time (bool; default false): the node clock follows /clock")
    return '\n'.join(lines)


def limits_from(v_max: float, w_max: float) -> Limits:
    """Limits from the `v_max`, `w_max` parameters (0.0 = unlimited)."""
    return Limits(v_max if v_max > 0.0 else math.inf, w_max if w_max > 0.0 else math.inf)

