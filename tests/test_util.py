"""Config limits: :func:`realm._util.bounded` fields checked by :func:`realm._util.check_bounds`."""

from __future__ import annotations

import dataclasses
import math

import pytest

from realm._util import bounded, check_bounds
from realm.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class _Limits:
    share: float = bounded(0.5, ge=0.0, le=1.0)
    rate: float = bounded(0.5, gt=0.0, lt=1.0)
    count: int = bounded(2, ge=1)
    scale: float = bounded(1.0, gt=0.0)
    cap: float = bounded(3.0, le=10.0)
    free: float = -5.0

    def __post_init__(self) -> None:
        check_bounds(self)


def test_defaults_and_field_defaults_are_kept() -> None:
    cfg = _Limits()
    assert (cfg.share, cfg.rate, cfg.count, cfg.scale, cfg.cap, cfg.free) == (0.5, 0.5, 2, 1.0, 3.0, -5.0)
    assert [f.default for f in dataclasses.fields(_Limits)] == [0.5, 0.5, 2, 1.0, 3.0, -5.0]


def test_limits_are_inclusive_or_exclusive_as_given() -> None:
    _Limits(share=0.0, count=1, cap=10.0)
    _Limits(share=1.0)
    for kw in ({"rate": 0.0}, {"rate": 1.0}, {"scale": 0.0}):
        with pytest.raises(ConfigError):
            _Limits(**kw)


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"share": 1.5}, "_Limits.share=1.5: must be in [0, 1]"),
        ({"rate": 1.0}, "_Limits.rate=1.0: must be in (0, 1)"),
        ({"count": 0}, "_Limits.count=0: must be >= 1"),
        ({"scale": -1.0}, "_Limits.scale=-1.0: must be > 0"),
        ({"cap": 11.0}, "_Limits.cap=11.0: must be <= 10"),
    ],
)
def test_the_error_names_the_class_field_value_and_limits(kw: dict, message: str) -> None:
    with pytest.raises(ConfigError) as e:
        _Limits(**kw)
    assert str(e.value) == message


def test_nan_is_outside_every_limit_and_the_first_bad_field_is_named() -> None:
    with pytest.raises(ConfigError, match=r"_Limits\.scale=nan"):
        _Limits(scale=math.nan)
    with pytest.raises(ConfigError, match=r"_Limits\.share="):
        _Limits(share=2.0, count=0)
    _Limits(free=math.nan)  # no limits, no check
