"""Drift shifts between checks follow the temperature (controller.job.thermal_slope)."""

from __future__ import annotations

import pytest

from controller.job.thermal_slope import ThermalSlope


def linear(t: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """A machine whose shifts are linear in temperature: 3.6 / -2.4 um/K top, 1 / 0.5 bottom."""
    dt = t - 20.0
    return ((0.0036 * dt, -0.0024 * dt), (0.001 * dt + 0.002, 0.0005 * dt))


def test_a_linear_machine_is_followed_between_checks() -> None:
    model = ThermalSlope()
    assert model.predict(20.0) is None
    model.checked(20.0, linear(20.0))
    assert model.predict(20.4) == linear(20.0)  # one check: no slope yet, the last shifts
    model.checked(20.5, linear(20.5))
    for t in (20.6, 20.9, 21.2):
        (tx, ty), (bx, by) = model.predict(t)  # type: ignore[misc]
        (ex, ey), (fx, fy) = linear(t)
        assert (tx, ty, bx, by) == pytest.approx((ex, ey, fx, fy), abs=1e-12)


def test_checks_closer_than_min_delta_keep_the_older_anchor() -> None:
    model = ThermalSlope(min_delta_k=0.3)
    model.checked(20.0, linear(20.0))
    model.checked(20.1, linear(20.1))  # by unit count, 0.1 K later: too close for a slope
    assert model.slope is None
    model.checked(20.35, linear(20.35))  # 0.35 K from the first: slope from that pair
    assert model.slope == pytest.approx((0.0036, -0.0024, 0.001, 0.0005))
    (tx, _), _ = model.predict(20.45)  # type: ignore[misc]
    assert tx == pytest.approx(linear(20.45)[0][0])


def test_extrapolation_and_slopes_are_bounded() -> None:
    model = ThermalSlope(max_extrapolation_k=0.5, max_slope_mm_per_k=0.002)
    model.checked(20.0, linear(20.0))
    model.checked(21.0, linear(21.0))
    assert model.slope == pytest.approx((0.002, -0.002, 0.001, 0.0005))
    (tx, _), _ = model.predict(30.0)  # type: ignore[misc]
    assert tx == pytest.approx(linear(21.0)[0][0] + 0.002 * 0.5)


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="min_delta_k"):
        ThermalSlope(min_delta_k=0.0)


def test_the_drift_keeper_applies_the_predicted_shifts_between_checks() -> None:
    from types import SimpleNamespace

    from controller.job.drift import DriftCorrectedCalibration, DriftMonitor
    from controller.job.drift_keeper import DriftKeeper

    cal = DriftCorrectedCalibration(SimpleNamespace())
    ctx = SimpleNamespace(cal=cal, config=SimpleNamespace(
        compensation=SimpleNamespace(drift_limit_mm=0.080, drift_temperature_k=0.5)))
    slope = ThermalSlope()
    slope.checked(20.0, linear(20.0))
    slope.checked(20.5, linear(20.5))
    keeper = DriftKeeper(ctx, DriftMonitor(), slope, lambda: 0, None, None, lambda: 0.0)
    keeper.follow_temperature(20.8)
    assert cal.top_mm == pytest.approx(linear(20.8)[0])
    assert cal.bottom_mm == pytest.approx(linear(20.8)[1])
    keeper.follow_temperature(None)  # not read: left as it was
    assert cal.top_mm == pytest.approx(linear(20.8)[0])
    far = ThermalSlope(max_slope_mm_per_k=1.0)
    far.checked(20.0, ((0.0, 0.0), (0.0, 0.0)))
    far.checked(20.5, ((0.05, 0.0), (0.0, 0.0)))
    DriftKeeper(ctx, DriftMonitor(), far, lambda: 0, None, None, lambda: 0.0
                ).follow_temperature(21.0)  # 0.1 mm predicted: beyond the limit, not applied
    assert cal.top_mm == pytest.approx(linear(20.8)[0])
