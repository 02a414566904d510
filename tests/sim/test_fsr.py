"""Tests of the FlX pad / FSR model: monotonic map, calibration, hysteresis, seeding."""

from __future__ import annotations

import numpy as np
import pytest

from hapticpose.drivers.sim.fsr import (
    ADC_MAX,
    FlxSensor,
    FsrConfig,
    adc_counts,
    fsr_force_n,
    play_operator,
)


def test_adc_map_is_monotonic_nonlinear_and_bounded() -> None:
    cfg = FsrConfig()
    f = np.linspace(0.0, 50.0, 2001)
    counts = adc_counts(np.column_stack([f, f]), np.ones(2), cfg)
    assert (np.diff(counts, axis=0) >= 0).all()
    assert counts.min() == 0.0 and counts.max() < ADC_MAX
    # Below the actuation force the FSR is open.
    assert (counts[f <= cfg.actuation_force_n] == 0).all()
    # Saturating, not linear: the second newton adds less than the first.
    c1, c2, c3 = adc_counts(np.array([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]), np.ones(2), cfg)[:, 0]
    assert c2 - c1 > c3 - c2 > 0


def test_force_from_deflection_ignores_negative_deflection() -> None:
    f = fsr_force_n(np.array([-0.01, 0.05]), np.array([0.3, 0.4]), 8.0)
    np.testing.assert_allclose(f, [0.3, 0.4 + 0.4])


def test_play_operator_has_hysteresis() -> None:
    y = np.zeros(2)
    up = []
    for x in np.linspace(0, 1, 11):
        y = play_operator(y, np.full(2, x), 0.1)
        up.append(y[0])
    down = []
    for x in np.linspace(1, 0, 11):
        y = play_operator(y, np.full(2, x), 0.1)
        down.append(y[0])
    # On the way up the output trails below the input, on the way down above it.
    assert up[5] == pytest.approx(0.4) and down[5] == pytest.approx(0.6)


def test_reference_calibration_equalises_the_100g_reading() -> None:
    cfg = FsrConfig(sensitivity_spread=0.3)
    sensor = FlxSensor(cfg, np.random.default_rng(3))
    assert not np.allclose(sensor.gain[0], sensor.gain[1])
    pre = np.asarray(cfg.preload_n)
    w = 0.1 * 9.81
    raw = adc_counts(pre + w, sensor.gain, cfg) - adc_counts(pre, sensor.gain, cfg)
    nominal = adc_counts(pre + w, np.ones(2), cfg) - adc_counts(pre, np.ones(2), cfg)
    np.testing.assert_allclose(raw * sensor.calibration_scale, nominal, rtol=1e-12)


def test_readings_are_integer_relative_noisy_and_seeded() -> None:
    cfg = FsrConfig()

    def run(seed: int) -> np.ndarray:
        s = FlxSensor(cfg, np.random.default_rng(seed))
        s.zero(np.zeros(2))
        return np.array([s.read(np.array([d, d])) for d in np.r_[np.zeros(20), np.full(20, 0.05)]])

    a, b, c = run(1), run(1), run(2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    np.testing.assert_array_equal(a, np.round(a))
    assert abs(a[:20].mean()) < 5.0  # relative to the open-hand baseline
    assert (a[20:].mean(axis=0) > 30).all()  # pressed pads read clearly above it
    assert a[:20].std() > 0  # noise


def test_class_and_pure_functions_agree_without_noise() -> None:
    cfg = FsrConfig(hysteresis_n=0.0, drift_n_per_step=0.0, adc_noise_counts=0.0)
    s = FlxSensor(cfg, np.random.default_rng(0))
    d = np.array([0.02, 0.07])
    force = fsr_force_n(d, np.asarray(cfg.preload_n), cfg.transmission_n_per_rad)
    expected = np.floor(adc_counts(force, s.gain, cfg))
    np.testing.assert_array_equal(s.raw(d), expected)


def test_contact_spread_changes_the_pressed_reading_from_grasp_to_grasp() -> None:
    """Each zeroing (grasp) redraws where the object seats on the pad; the open pad is unchanged."""
    quiet = dict(hysteresis_n=0.0, drift_n_per_step=0.0, adc_noise_counts=0.0)

    def pressed_per_grasp(spread: float) -> np.ndarray:
        s = FlxSensor(FsrConfig(contact_spread=spread, **quiet), np.random.default_rng(4))
        out = []
        for _ in range(30):
            s.zero(np.zeros(2))
            assert np.all(s.read(np.zeros(2)) == 0)  # open pad: the baseline itself
            out.append(s.read(np.full(2, 0.03)))
        return np.array(out)

    fixed, spread = pressed_per_grasp(0.0), pressed_per_grasp(0.35)
    assert fixed.std(axis=0).max() == 0.0
    rel = spread.std(axis=0) / spread.mean(axis=0)
    assert (rel > 0.15).all() and (rel < 0.7).all()
