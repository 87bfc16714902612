"""Sample records: validation of finiteness and ranges."""

from __future__ import annotations

import math

import pytest

from cardiopace.devices.errors import DeviceError, InvalidSampleError
from cardiopace.devices.samples import (
    ACC_MAX_MS2,
    AccSample,
    CadenceSample,
    HrSample,
    RespSample,
    RrSample,
)


def test_valid_records_keep_their_values() -> None:
    assert HrSample(1.0, 72.0).bpm == 72.0
    assert RrSample(2.0, 0.8).rr_s == 0.8
    assert AccSample(0.0, 0.1, -9.81, 0.2).ay == -9.81
    assert RespSample(3.0, -512.5).value == -512.5
    assert CadenceSample(4.0, 0.4).hz == 0.4


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda: HrSample(0.0, 301.0), "bpm"),
        (lambda: HrSample(0.0, -1.0), "bpm"),
        (lambda: HrSample(0.0, math.nan), "bpm"),
        (lambda: RrSample(0.0, 0.19), "rr_s"),
        (lambda: RrSample(0.0, 3.01), "rr_s"),
        (lambda: AccSample(0.0, ACC_MAX_MS2 * 1.01, 0.0, 0.0), "ax"),
        (lambda: AccSample(0.0, 0.0, 0.0, -math.inf), "az"),
        (lambda: RespSample(0.0, math.inf), "value"),
        (lambda: CadenceSample(0.0, 5.5), "hz"),
        (lambda: HrSample(-1.0, 60.0), "t"),
        (lambda: HrSample(math.nan, 60.0), "t"),
    ],
)
def test_out_of_range_fields_are_named(build: object, field: str) -> None:
    with pytest.raises(InvalidSampleError, match=rf"^{field} must"):
        build()  # type: ignore[operator]


def test_error_hierarchy_is_on_builtins() -> None:
    with pytest.raises(ValueError):
        HrSample(0.0, 400.0)
    assert issubclass(InvalidSampleError, DeviceError)
    assert issubclass(DeviceError, RuntimeError)


def test_records_are_frozen() -> None:
    s = HrSample(0.0, 60.0)
    with pytest.raises(AttributeError):
        s.bpm = 70.0  # type: ignore[misc]
