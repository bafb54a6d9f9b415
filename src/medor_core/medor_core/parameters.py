"""Node parameters declared once, with descriptors that carry their ranges, choices and read-only flag.

Every medor node lists its parameters as :class:`ParameterSpec` values (default, description,
range or choices, read-only), declares them with :func:`declare_parameters` and gets their values
back as a dict. A value that breaks its spec (wrong type, out of range, not one of the choices)
raises :class:`ParameterError`, whose text names the parameter, the value and where the value came
from (the ``--params-file`` that set it, a ``-p`` override, or the default), so that every node
fails at start-up with the same kind of message::

    sim_node: error: parameter 'backend' = 'bullet' (from config/sim.yaml): not one of ('mujoco', 'pybullet')

Read-only parameters are refused at run time by rclpy itself; :func:`refuse_unappliable_changes`
adds a set-parameters callback that checks the choices of the others (rclpy checks ranges and types).
:func:`resolve_parameters` gives, without a node, the values a node declaring the same specs would
start with (a runner that starts the node says what it will plan with, and refuses what the node
would refuse, with the same kind of message).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import yaml
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException


class ParameterError(ValueError):
    """A node parameter has a value the node cannot run with; the text names it, its value and source."""


@dataclass(frozen=True)
class ParameterSpec:
    """One parameter: ``low``/``high`` bound a number (inclusive), ``choices`` a string; ``read_only``
    parameters cannot change after start-up (most cannot: they size or load something)."""

    name: str
    default: bool | int | float | str
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()
    read_only: bool = True

    def descriptor(self) -> ParameterDescriptor:
        descriptor = ParameterDescriptor(name=self.name, description=self.description, read_only=self.read_only)
        if self.low is not None or self.high is not None:
            if isinstance(self.default, bool) or not isinstance(self.default, (int, float)):
                raise TypeError(f"{self.name}: only numbers take a range")
            if isinstance(self.default, int):
                descriptor.integer_range = [IntegerRange(from_value=int(self.low), to_value=int(self.high), step=1)]
            else:
                descriptor.floating_point_range = [FloatingPointRange(from_value=float(self.low),
                                                                      to_value=float(self.high), step=0.0)]
        if self.choices:
            descriptor.additional_constraints = "one of: " + ", ".join(self.choices)
        return descriptor

    def problem(self, value) -> str | None:
        """Why ``value`` breaks this spec (the checks rclpy's descriptor does not make), or None."""
        if self.choices and value not in self.choices:
            return f"not one of {self.choices}"
        if isinstance(value, float) and not math.isfinite(value):
            return "not finite"
        return None


_KINDS = {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}


def command_line_value(text: str) -> bool | int | float | str:
    """The value of ``-p name:=text`` as a node receives it: ``text`` read as a YAML scalar (``1`` an
    integer, ``1.0`` a number, ``true`` a boolean, ``'""'`` the empty string, anything else itself)."""
    value = yaml.safe_load(str(text))
    return "" if value is None else value


def resolve_parameters(specs: list[ParameterSpec], layers: Iterable[tuple[str, Mapping]]) -> dict:
    """{name: value} a node declaring ``specs`` starts with when ``layers`` set them: (source,
    {name: typed value}) pairs, later ones overriding earlier ones (a params file's entries, then
    ``-p`` overrides read by :func:`command_line_value`). Checked as a node checks them (the type of
    the default, ``low``/``high``, choices, finiteness); ParameterError names the parameter, its value
    and the layer it came from. Names no spec declares are ignored, as a node ignores them."""
    given: dict[str, tuple[object, str]] = {}
    for source, values in layers:
        given.update({name: (value, source) for name, value in values.items()})
    resolved = {}
    for spec in specs:
        value, source = given.get(spec.name, (spec.default, "default"))
        if type(value) is not type(spec.default):  # noqa: E721 - rclpy takes no int for a double, no bool for an int
            raise ParameterError(f"parameter '{spec.name}' = {value!r} (from {source}): expected "
                                 f"{_KINDS[type(spec.default)]} like the default {spec.default!r}")
        if spec.low is not None and not spec.low <= value <= spec.high:
            raise ParameterError(f"parameter '{spec.name}' = {value!r} (from {source}): outside "
                                 f"[{spec.low}, {spec.high}]")
        problem = spec.problem(value)
        if problem:
            raise ParameterError(f"parameter '{spec.name}' = {value!r} (from {source}): {problem}")
        resolved[spec.name] = value
    return resolved


def parameter_source(node_name: str, name: str, args: list[str] | None) -> str:
    """Where the value of ``name`` came from in the command line ``args``: "-p name:=value", the last
    ``--params-file`` that sets it for ``node_name`` (or ``/**``), else "default"."""
    source = "default"
    args = list(args or [])
    for i, arg in enumerate(args):
        following = args[i + 1] if i + 1 < len(args) else ""
        if arg in ("-p", "--param") and following.split(":=", 1)[0] == name:
            source = f"-p {following}"
        elif arg == "--params-file" and following:
            try:
                document = yaml.safe_load(Path(following).read_text()) or {}
            except (OSError, yaml.YAMLError):
                continue
            for key in (node_name, "/" + node_name, "/**"):
                if name in ((document.get(key) or {}).get("ros__parameters") or {}):
                    source = following
    return source


def declare_parameters(node, specs: list[ParameterSpec], args: list[str] | None = None) -> dict:
    """Declare ``specs`` on ``node``; returns {name: value}. Raises ParameterError at the first bad value."""
    values = {}
    for spec in specs:
        where = lambda: parameter_source(node.get_name(), spec.name, args)  # noqa: E731
        try:
            value = node.declare_parameter(spec.name, spec.default, spec.descriptor()).value
        except InvalidParameterTypeException as error:
            kind = _KINDS[type(spec.default)]
            raise ParameterError(f"parameter '{spec.name}' (from {where()}): expected {kind} like the default "
                                 f"{spec.default!r} ({error})") from None
        except InvalidParameterValueException as error:
            bounds = f"[{spec.low}, {spec.high}]" if spec.low is not None else "its descriptor"
            raise ParameterError(f"parameter '{spec.name}' (from {where()}): outside {bounds}: {error}") from None
        problem = spec.problem(value)
        if problem:
            raise ParameterError(f"parameter '{spec.name}' = {value!r} (from {where()}): {problem}")
        values[spec.name] = value
    return values


def refuse_unappliable_changes(node, specs: list[ParameterSpec]) -> None:
    """A set-parameters callback that refuses values breaking a spec (choices, finiteness). rclpy
    itself refuses read-only parameters, undeclared names, wrong types and out-of-range numbers."""
    by_name = {spec.name: spec for spec in specs}

    def check(parameters) -> SetParametersResult:
        for parameter in parameters:
            spec = by_name.get(parameter.name)
            problem = spec.problem(parameter.value) if spec is not None else None
            if problem:
                return SetParametersResult(successful=False, reason=f"{parameter.name} = {parameter.value!r}: {problem}")
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(check)
