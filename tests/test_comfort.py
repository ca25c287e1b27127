"""Ride comfort metrics against the standards' tabulated values and closed forms."""

from __future__ import annotations

import numpy as np
import pytest

from orchestrator import comfort

FS_HZ = 1000.0

# ISO 2631-1:1997 Table 3, weighting Wk (factor x 1000) at one-third-octave centres
ISO_TABLE3_WK = {
    0.5: 418,
    1.0: 482,
    2.0: 531,
    4.0: 967,
    5.0: 1039,
    6.3: 1054,
    8.0: 1036,
    10.0: 988,
    16.0: 768,
    31.5: 405,
    63.0: 186,
}


def sine(f_hz: float, amplitude_m_s2: float, duration_s: float = 10.0) -> np.ndarray:
    """A sinusoid sampled at FS_HZ with a whole number of periods."""
    t = np.arange(int(duration_s * FS_HZ)) / FS_HZ
    return amplitude_m_s2 * np.sin(2 * np.pi * f_hz * t)


@pytest.mark.parametrize("f_hz, table_x1000", sorted(ISO_TABLE3_WK.items()))
def test_wk_gain_matches_iso2631_table3(f_hz: float, table_x1000: int) -> None:
    # the standard's tolerance is +-1 dB; the exact filter is within 1 % of the table
    assert comfort.wk_gain(f_hz) == pytest.approx(table_x1000 / 1000.0, rel=0.01)


@pytest.mark.parametrize("f_hz", [1.0, 5.0, 8.0, 20.0])
def test_weighted_rms_of_a_sinusoid_is_gain_times_rms(f_hz: float) -> None:
    acc = sine(f_hz, 0.7)
    expected = comfort.wk_gain(f_hz) * 0.7 / np.sqrt(2.0)
    assert comfort.iso2631_weighted_rms(acc, FS_HZ) == pytest.approx(expected, rel=1e-3)


def test_wk_is_near_one_between_4_and_8_hz_and_removes_dc() -> None:
    assert np.all(np.abs(comfort.wk_gain(np.array([4.5, 5.0, 6.3, 8.0])) - 1.0) < 0.07)
    assert comfort.iso2631_weighted_rms(np.full(5000, 3.0), FS_HZ) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("f_hz", [1.0, 2.0, 4.0, 6.0, 10.0])
def test_sperling_of_a_sinusoid_matches_the_closed_formula(f_hz: float) -> None:
    amplitude = 0.5  # m/s^2 = 50 cm/s^2
    expected = (50.0 * comfort.sperling_weighting(f_hz)) ** 0.3
    assert comfort.sperling_wz(sine(f_hz, amplitude), FS_HZ) == pytest.approx(float(expected), rel=1e-6)
    assert comfort.sperling_wz_of_harmonic(amplitude, f_hz) == pytest.approx(float(expected), rel=1e-12)


@pytest.mark.parametrize("f_hz", [1.0, 2.0, 4.0, 10.0])
def test_smooth_and_piecewise_sperling_forms_agree(f_hz: float) -> None:
    # B(f) is the smooth fit of Sperling's 0.896 (F(f)/f)^(1/10); they agree within a few %
    acc = sine(f_hz, 0.3)
    assert comfort.sperling_wz(acc, FS_HZ) == pytest.approx(comfort.sperling_wz_piecewise(acc, FS_HZ), rel=0.03)


def test_sperling_grows_as_amplitude_to_the_0_3() -> None:
    ratio = comfort.sperling_wz(sine(2.0, 2.0), FS_HZ) / comfort.sperling_wz(sine(2.0, 1.0), FS_HZ)
    assert ratio == pytest.approx(2.0**0.3, rel=1e-9)


def test_sperling_of_two_harmonics_combines_as_the_tenth_power_sum() -> None:
    acc = sine(2.0, 0.4) + sine(7.0, 0.2)
    w1, w2 = comfort.sperling_wz_of_harmonic(0.4, 2.0), comfort.sperling_wz_of_harmonic(0.2, 7.0)
    assert comfort.sperling_wz(acc, FS_HZ) == pytest.approx((w1**10 + w2**10) ** 0.1, rel=1e-6)


def test_ride_comfort_keys_and_short_records() -> None:
    out = comfort.ride_comfort(sine(3.0, 0.1), FS_HZ)
    assert set(out) == {"sperling_wz", "iso2631_wrms_m_s2"}
    assert np.isnan(comfort.sperling_wz(np.zeros(2), FS_HZ))
