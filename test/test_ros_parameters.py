"""Node parameters from the option dataclasses: declared with descriptions, read, validated."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
import rclpy
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter

from vio_ros.core.options import OptionsError, PipelineOptions
from vio_ros.ros.parameters import declare_options, option_descriptions, read_options


@pytest.fixture
def context() -> Iterator[Context]:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def make_node(ctx: Context, overrides: list[Parameter] | None = None) -> Node:
    node = Node("vio_params_test", context=ctx, parameter_overrides=overrides or [])
    declare_options(node)
    return node


def test_every_option_is_declared_with_its_default_and_description(context: Context) -> None:
    node = make_node(context)
    try:
        assert read_options(node) == PipelineOptions()
        d = node.describe_parameter("filter.vo_sigma_p")
        assert "VO position noise" in d.description
        assert len(option_descriptions()) > 40
    finally:
        node.destroy_node()


def test_overrides_are_read(context: Context) -> None:
    node = make_node(context, [Parameter("filter.vo_sigma_p", value=0.25),
                               Parameter("init.initial_scale", value=2)])
    try:
        o = read_options(node)
        assert o.filter.vo_sigma_p == 0.25 and o.init.initial_scale == 2.0
    finally:
        node.destroy_node()


def test_invalid_values_fail_naming_the_parameter(context: Context) -> None:
    node = make_node(context, [Parameter("filter.vo_sigma_p", value=-1.0)])
    try:
        with pytest.raises(OptionsError, match=r"parameter filter\.vo_sigma_p = -1\.0"):
            read_options(node)
    finally:
        node.destroy_node()


def test_wrong_types_fail_naming_the_parameter(context: Context) -> None:
    node = make_node(context, [Parameter("filter.vo_sigma_p", value="big")])
    try:
        with pytest.raises(OptionsError, match=r"^parameter filter\.vo_sigma_p = 'big'"):
            read_options(node)
    finally:
        node.destroy_node()
