"""
ROS parameters declared from the core option dataclasses, and read back validated.

The dataclass field comments in :mod:`vio_ros.core.options` are the one source of the
descriptions: every option becomes a parameter ``<section>.<name>`` (e.g. ``filter.vo_sigma_p``)
with its default, type and description; invalid values raise :class:`OptionsError` naming the
parameter, so the node fails at start-up instead of running with a bad setting.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import sys
from typing import Any

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node

from vio_ros.core import options as core_options
from vio_ros.core.options import OptionsError, PipelineOptions, apply_overrides

_FIELD = re.compile(r"^\s+(\w+): [^=]+= [^#]+#\s*(.+)$")


def option_descriptions() -> dict[str, str]:
    """Map every option field name to the comment beside it in vio_ros/core/options.py."""
    out: dict[str, str] = {}
    for line in inspect.getsource(core_options).splitlines():
        m = _FIELD.match(line)
        if m:
            out.setdefault(m.group(1), m.group(2).strip())
    return out


def _sections(options: PipelineOptions) -> list[tuple[str, Any]]:
    return [(f.name, getattr(options, f.name)) for f in dataclasses.fields(options)]


def option_range(section: str, name: str) -> str:
    """
    Find the valid range of one numeric option by asking its validation (e.g. "> 0").

    The dataclasses' ``validate`` is the one place the ranges are written; this probes it with
    values below, at and above zero and a very large one, so the parameter descriptors cannot
    disagree with what start-up accepts.
    """
    def ok(value: float) -> bool:
        opts = PipelineOptions()
        obj = getattr(opts, section)
        current = getattr(obj, name)
        setattr(obj, name, type(current)(value))
        try:
            obj.validate()
        except OptionsError as exc:
            return f".{name} " not in str(exc) and not str(exc).split(":")[0].endswith(name)
        return True

    value = getattr(getattr(PipelineOptions(), section), name)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return ""
    lower = "any" if ok(-1) else (">= 0" if ok(0) else "> 0")
    upper = "" if ok(1e9 if isinstance(value, float) else 10**9) else ", bounded above"
    return "" if lower == "any" and not upper else f"{lower}{upper}"


def declare_options(node: Node, options: PipelineOptions | None = None) -> None:
    """Declare ``<section>.<field>`` parameters with the defaults of ``options``."""
    options = options or PipelineOptions()
    desc = option_descriptions()
    for section, obj in _sections(options):
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            # floats accept integer overrides (``initial_scale:=2``); read_options type-checks
            node.declare_parameter(f"{section}.{f.name}", value, ParameterDescriptor(
                description=desc.get(f.name, ""), dynamic_typing=isinstance(value, float),
                additional_constraints=option_range(section, f.name)))


def read_options(node: Node) -> PipelineOptions:
    """Read the declared option parameters back into a validated PipelineOptions."""
    options = PipelineOptions()
    values: dict[str, dict[str, Any]] = {}
    for section, obj in _sections(options):
        values[section] = {}
        for f in dataclasses.fields(obj):
            name = f"{section}.{f.name}"
            value = node.get_parameter(name).value
            if isinstance(getattr(obj, f.name), float) and isinstance(value, int) \
                    and not isinstance(value, bool):
                value = float(value)
            values[section][f.name] = value
    try:
        apply_overrides(options, values, "parameter")
        options.validate()
    except OptionsError as exc:
        raise OptionsError(_parameter_names(str(exc))) from None
    return options


def _parameter_names(message: str) -> str:
    """Rewrite ``FilterOptions.vo_sigma_p`` as the parameter name ``filter.vo_sigma_p``."""
    for section, cls in (("filter", "FilterOptions"), ("init", "InitOptions"),
                         ("vo", "VoOptions")):
        message = message.replace(f"{cls}.", f"parameter {section}.")
    return message.replace("parameter.", "parameter ")


_RCL_SOURCE = re.compile(r",? at /\S+:\d+")  # rcl's C source positions in its messages


def init_ros(args: list[str], prog: str) -> int | None:
    """
    Run ``rclpy.init(args=args)``; on bad ROS arguments print one line and return an exit code.

    rcl rejects unknown ROS arguments, a ``-p`` without a rule and a params file it cannot open
    or parse; rclpy raises those with a traceback's worth of C source positions. Here they are
    one line on stderr, ``<prog>: error: ...``, and exit code 2 (1 when rcl failed for another
    reason than its arguments). None when ROS is up.
    """
    try:
        rclpy.init(args=args)
    except _rclpy.UnknownROSArgsError as exc:
        print(f"{prog}: error: unknown ROS arguments {exc}", file=sys.stderr)
        return 2
    except _rclpy.RCLError as exc:
        text = _RCL_SOURCE.sub("", str(exc)).strip()
        about_args = "/rcl/arguments.c" in str(exc)  # where rcl parses its arguments
        print(f"{prog}: error: {'the ROS arguments: ' if about_args else ''}{text}",
              file=sys.stderr)
        return 2 if about_args else 1
    return None
