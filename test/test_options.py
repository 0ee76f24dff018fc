"""Options from a YAML mapping: names and types checked, each error naming the option."""

from __future__ import annotations

from typing import Any

import pytest

from vio_ros.core.options import OptionsError, PipelineOptions, apply_overrides
from vio_ros.core.records import bound_records


@pytest.mark.parametrize(("values", "says"), [
    ({"filter": {"repivot": 1}}, "cfg.filter.repivot = 1: expected true/false"),
    ({"vo": {"max_features": True}}, "cfg.vo.max_features = True: expected an integer"),
    ({"vo": {"max_features": 2.5}}, "cfg.vo.max_features = 2.5: expected an integer"),
    ({"filter": {"vo_sigma_p": True}}, "cfg.filter.vo_sigma_p = True: expected a number"),
    ({"filter": {"vo_sigma_p": "a lot"}}, "cfg.filter.vo_sigma_p = 'a lot': expected a number"),
    ({"filter": 3}, "cfg.filter: expected a mapping"),
    ({"filter": {"no_such": 1}}, "cfg.filter: unknown option 'no_such'"),
    # beyond any meaningful value (1e200 overflowed the noise's square with a traceback)
    ({"filter": {"imu_noise_inflation": 1e200}},
     "cfg.filter.imu_noise_inflation = 1e+200: expected a finite number within +-1e+09"),
    ({"init": {"align_max_window_s": float("inf")}},
     "cfg.init.align_max_window_s = inf: expected a finite number"),
    ({"filter": {"vo_sigma_p": "nan"}}, "cfg.filter.vo_sigma_p = nan: expected a finite"),
    ({"vo": {"max_features": 10**10}}, "cfg.vo.max_features = 10000000000: expected a finite"),
    ({"filter": {"gravity": -2e9}}, "cfg.filter.gravity = -2000000000.0: expected a finite"),
])
def test_a_wrong_option_is_named_with_what_it_expects(
        values: dict[str, object], says: str) -> None:
    with pytest.raises(OptionsError) as err:
        apply_overrides(PipelineOptions(), values, "cfg")
    assert str(err.value).startswith(says)


def test_numbers_are_taken_as_yaml_writes_them() -> None:
    o = PipelineOptions()
    apply_overrides(o, {"filter": {"vo_sigma_p": "1e-3", "vo_sigma_theta": 2},
                        "vo": {"max_features": 300}}, "cfg")
    assert o.filter.vo_sigma_p == 1e-3 and o.filter.vo_sigma_theta == 2.0
    assert isinstance(o.filter.vo_sigma_theta, float) and o.vo.max_features == 300


@pytest.mark.parametrize("value", [1e7, 1e-7, -1.0])
def test_a_configured_lambda0_no_vo_has_is_refused(value: float) -> None:
    o = PipelineOptions()
    apply_overrides(o, {"init": {"initial_scale": value}}, "cfg")
    with pytest.raises(OptionsError, match=r"InitOptions.initial_scale = .*: must be 0 \(auto\) "
                                           r"or in \[1e-06, 1e\+06\]"):
        o.validate()


def test_the_largest_magnitude_is_accepted() -> None:
    o = PipelineOptions()
    apply_overrides(o, {"filter": {"buffer_duration_s": 1e9}, "vo": {"max_features": 10**9}},
                    "cfg")
    assert o.filter.buffer_duration_s == 1e9 and o.vo.max_features == 10**9


def test_records_are_bound_in_halves_keeping_the_newest() -> None:
    recs: list[Any] = list(range(20))  # stand-ins: the bound does not look inside
    bound_records(recs, 10)
    assert recs == list(range(20))  # up to twice the bound: untouched
    recs.append(20)
    bound_records(recs, 10)
    assert recs == list(range(11, 21))
    bound_records(recs, None)
    assert len(recs) == 10
