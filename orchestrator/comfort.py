"""Ride comfort of a vertical acceleration record: Sperling's Wz and ISO 2631-1 weighted RMS.

Both are pure functions of an acceleration record ``acc`` [m/s^2] sampled at ``fs_hz`` [Hz].

* **Sperling ride index** Wz (Sperling 1941; as used by ORE C116 / UIC 513R and, with the
  same weighting, GB 5599): for a harmonic of peak amplitude ``a`` [cm/s^2] at ``f`` [Hz],
  ``Wz = (a^3 B(f)^3)^(1/10)`` with the vertical weighting

      B(f) = 0.588 sqrt( (1.911 f^2 + (0.25 f^2)^2) / ((1 - 0.277 f^2)^2 + (1.563 f - 0.0368 f^3)^2) ),

  and the spectral lines ``i`` of a record combine as ``Wz = (sum_i Wz_i^10)^(1/10)``.
  This is the smooth form of Sperling's ``Wz = 0.896 (a^3 F(f) / f)^(1/10)`` with the
  piecewise correction ``F(f) = 0.325 f^2`` (0.5-5.9 Hz), ``400 / f^2`` (5.9-20 Hz),
  ``1`` (> 20 Hz) (Garg and Dukkipati, *Dynamics of Railway Vehicle Systems*, 1984, Sec. 12);
  :func:`sperling_wz_piecewise` gives that form for comparison. Scale: 1 very good,
  2 good, 2.5 almost good, 3 satisfactory, 3.5 just running, 4 not running-fit.
* **ISO 2631-1:1997** frequency-weighted RMS with the vertical weighting Wk of Annex A
  (band limits 0.4 / 100 Hz, acceleration-velocity transition f3 = f4 = 12.5 Hz, Q4 = 0.63,
  upward step f5 = 2.37 Hz, Q5 = 0.91, f6 = 3.35 Hz, Q6 = 0.91), applied in the frequency
  domain with the exact analog transfer function (no bilinear warping near Nyquist).

The spectral-line sum of Sperling depends on the frequency resolution for a broadband record
(finer lines -> smaller amplitudes), so the record is cut into windows of ``window_s``
(default 5 s, 0.2 Hz lines) and ``sum_i Wz_i^10`` is averaged over the windows; records
shorter than one window are taken whole.
"""

from __future__ import annotations

import numpy as np

# ISO 2631-1 Annex A, Table A.2, weighting Wk (vertical, z-axis, seated)
WK_PARAMETERS: dict[str, float] = {
    "f1_hz": 0.4,
    "f2_hz": 100.0,
    "f3_hz": 12.5,
    "f4_hz": 12.5,
    "q4": 0.63,
    "f5_hz": 2.37,
    "q5": 0.91,
    "f6_hz": 3.35,
    "q6": 0.91,
}
SPERLING_BAND_HZ = (0.5, 30.0)  # frequency band of the Sperling sum [Hz]
SPERLING_WINDOW_S = 5.0  # window of one Sperling spectrum [s]


# --- ISO 2631-1 ------------------------------------------------------------------------------
def wk_response(f_hz: np.ndarray | float) -> np.ndarray:
    """Complex analog response of the ISO 2631-1 Wk weighting at frequencies ``f_hz`` [Hz].

    Product of the band limit (2nd-order Butterworth high-pass at f1 and low-pass at f2),
    the acceleration-velocity transition Ht and the upward step Hs (ISO 2631-1 Annex A.2).
    """
    p = WK_PARAMETERS
    s = 2j * np.pi * np.asarray(f_hz, dtype=float)
    w1, w2, w3, w4, w5, w6 = (2 * np.pi * p[k] for k in ("f1_hz", "f2_hz", "f3_hz", "f4_hz", "f5_hz", "f6_hz"))
    with np.errstate(divide="ignore", invalid="ignore"):
        high_pass = np.where(s == 0, 0.0, 1.0 / (1.0 + np.sqrt(2.0) * w1 / s + (w1 / s) ** 2))
    low_pass = 1.0 / (1.0 + np.sqrt(2.0) * s / w2 + (s / w2) ** 2)
    transition = (1.0 + s / w3) / (1.0 + s / (p["q4"] * w4) + (s / w4) ** 2)
    step = (1.0 + s / (p["q5"] * w5) + (s / w5) ** 2) / (1.0 + s / (p["q6"] * w6) + (s / w6) ** 2) * (w5 / w6) ** 2
    return high_pass * low_pass * transition * step


def wk_gain(f_hz: np.ndarray | float) -> np.ndarray:
    """|Wk(f)|, the ISO 2631-1 vertical weighting factor (Table 3 lists it x 1000)."""
    return np.abs(wk_response(f_hz))


def wk_weighted(acc_m_s2: np.ndarray, fs_hz: float) -> np.ndarray:
    """The Wk-weighted acceleration [m/s^2]: the record filtered by Wk in the frequency domain."""
    acc = np.asarray(acc_m_s2, dtype=float)
    spectrum = np.fft.rfft(acc)
    f = np.fft.rfftfreq(acc.size, d=1.0 / fs_hz)
    return np.fft.irfft(spectrum * wk_response(f), n=acc.size)


def iso2631_weighted_rms(acc_m_s2: np.ndarray, fs_hz: float) -> float:
    """ISO 2631-1 frequency-weighted RMS a_w [m/s^2] of a vertical acceleration record (Wk)."""
    acc = np.asarray(acc_m_s2, dtype=float)
    if acc.size < 2:
        return float("nan")
    weighted = wk_weighted(acc, fs_hz)
    return float(np.sqrt(np.mean(weighted**2)))


# --- Sperling --------------------------------------------------------------------------------
def sperling_weighting(f_hz: np.ndarray | float) -> np.ndarray:
    """Sperling's vertical frequency weighting B(f) (dimensionless), ``f`` in Hz."""
    f = np.asarray(f_hz, dtype=float)
    numerator = 1.911 * f**2 + (0.25 * f**2) ** 2
    denominator = (1.0 - 0.277 * f**2) ** 2 + (1.563 * f - 0.0368 * f**3) ** 2
    return 0.588 * np.sqrt(numerator / denominator)


def sperling_correction_piecewise(f_hz: np.ndarray | float) -> np.ndarray:
    """Sperling's piecewise vertical correction factor F(f) (0.325 f^2, 400/f^2, 1)."""
    f = np.asarray(f_hz, dtype=float)
    return np.where(f < 5.9, 0.325 * f**2, np.where(f < 20.0, 400.0 / np.maximum(f, 1e-12) ** 2, 1.0))


def amplitude_spectrum(acc: np.ndarray, fs_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """(frequencies [Hz], one-sided peak amplitudes [same unit as ``acc``]) of a record."""
    acc = np.asarray(acc, dtype=float)
    n = acc.size
    amplitude = np.abs(np.fft.rfft(acc - acc.mean())) * 2.0 / n
    amplitude[0] = 0.0
    if n % 2 == 0:
        amplitude[-1] /= 2.0  # the Nyquist line is not doubled
    return np.fft.rfftfreq(n, d=1.0 / fs_hz), amplitude


def _windows(acc: np.ndarray, fs_hz: float, window_s: float) -> list[np.ndarray]:
    n = int(round(window_s * fs_hz))
    if acc.size <= n:
        return [acc]
    return [acc[i : i + n] for i in range(0, acc.size - n + 1, n)]


def _sperling_sum(acc_cm_s2: np.ndarray, fs_hz: float, weight, band_hz: tuple[float, float]) -> float:
    f, a = amplitude_spectrum(acc_cm_s2, fs_hz)
    inside = (f >= band_hz[0]) & (f <= band_hz[1])
    return float(np.sum(weight(f[inside], a[inside])))


def sperling_wz(
    acc_m_s2: np.ndarray,
    fs_hz: float,
    band_hz: tuple[float, float] = SPERLING_BAND_HZ,
    window_s: float = SPERLING_WINDOW_S,
) -> float:
    """Sperling ride index Wz (vertical) of an acceleration record [m/s^2] sampled at ``fs_hz``.

    ``Wz = (mean over windows of sum_i (a_i B(f_i))^3)^(1/10)``, ``a_i`` the peak amplitude
    [cm/s^2] of spectral line ``f_i`` in ``band_hz`` (see the module docstring).
    """
    acc = np.asarray(acc_m_s2, dtype=float) * 100.0  # cm/s^2
    if acc.size < 4:
        return float("nan")
    sums = [
        _sperling_sum(w, fs_hz, lambda f, a: (a * sperling_weighting(f)) ** 3, band_hz) for w in _windows(acc, fs_hz, window_s)
    ]
    return float(np.mean(sums) ** 0.1)


def sperling_wz_piecewise(
    acc_m_s2: np.ndarray,
    fs_hz: float,
    band_hz: tuple[float, float] = SPERLING_BAND_HZ,
    window_s: float = SPERLING_WINDOW_S,
) -> float:
    """Wz in Sperling's piecewise form ``0.896 (sum_i a_i^3 F(f_i) / f_i)^(1/10)``, a_i in cm/s^2."""
    acc = np.asarray(acc_m_s2, dtype=float) * 100.0
    if acc.size < 4:
        return float("nan")
    sums = [
        _sperling_sum(w, fs_hz, lambda f, a: a**3 * sperling_correction_piecewise(f) / f, band_hz)
        for w in _windows(acc, fs_hz, window_s)
    ]
    return float(0.896 * np.mean(sums) ** 0.1)


def sperling_wz_of_harmonic(amplitude_m_s2: float, f_hz: float) -> float:
    """Closed form Wz = (a B(f))^(3/10) of one harmonic of peak amplitude [m/s^2] at ``f_hz``."""
    return float((amplitude_m_s2 * 100.0 * sperling_weighting(f_hz)) ** 0.3)


def ride_comfort(acc_m_s2: np.ndarray, fs_hz: float) -> dict[str, float]:
    """The comfort metrics of a car body vertical acceleration record, keyed as in summary.json."""
    acc = np.asarray(acc_m_s2, dtype=float)
    acc = acc[np.isfinite(acc)]
    return {"sperling_wz": sperling_wz(acc, fs_hz), "iso2631_wrms_m_s2": iso2631_weighted_rms(acc, fs_hz)}
