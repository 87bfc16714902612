"""Synthetic chest-belt beats from a heart-rate trajectory (integral pulse frequency modulation).

A beat occurs each time the integral of the instantaneous heart rate (in beats/s) passes
a whole number: the IPFM model of the sino-atrial node (Bayly 1968; Mateo & Laguna,
IEEE Trans. Biomed. Eng. 47 (2000) 985-996, doi:10.1109/10.855925). Heart-rate
variability is added as respiratory sinus arrhythmia (a sinusoid at the breathing rate)
and a slower low-frequency component (~0.1 Hz), both as fractions of the mean HR.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cardiopace.science._checks import as_1d_finite, check_positive
from cardiopace.science.errors import InvalidInputError

__all__ = ["beat_times_from_hr"]


def beat_times_from_hr(
    hr_bpm: ArrayLike,
    fs: float,
    *,
    rsa_frac: float = 0.0,
    lf_frac: float = 0.0,
    resp_hz: float = 0.25,
    lf_hz: float = 0.1,
    rng: np.random.Generator | None = None,
) -> NDArray[np.float64]:
    """Beat time stamps (s) for a heart rate sampled at ``fs``.

    Parameters
    ----------
    hr_bpm : array_like, bpm
        Instantaneous heart rate at ``t = k / fs``; must be > 0.
    fs : float, Hz
        Sample rate of ``hr_bpm`` (100 Hz or more keeps the beat timing error below 5 ms).
    rsa_frac, lf_frac : float
        Amplitudes of the respiratory and low-frequency modulation, as fractions of HR.
    resp_hz, lf_hz : float, Hz
        Their frequencies.
    rng : numpy.random.Generator, optional
        Draws the random phases of the modulation (fixed phases 0 when None).

    Returns
    -------
    ndarray, s
        Strictly increasing beat times inside ``[0, len(hr_bpm) / fs)``.
    """
    hr = as_1d_finite(hr_bpm, "hr_bpm", min_len=2)
    f = check_positive(fs, "fs", unit="Hz")
    if np.any(hr <= 0):
        raise InvalidInputError("hr_bpm must be > 0")
    t = np.arange(hr.size) / f
    ph = rng.uniform(0, 2 * np.pi, 2) if rng is not None else np.zeros(2)
    mod = 1.0 + rsa_frac * np.sin(2 * np.pi * resp_hz * t + ph[0])
    mod += lf_frac * np.sin(2 * np.pi * lf_hz * t + ph[1])
    rate = hr * mod / 60.0  # beats per second
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) / f)])
    n_beats = int(np.floor(cum[-1]))
    # the k-th beat is where the integral reaches k (linear interpolation between samples)
    return np.interp(np.arange(1, n_beats + 1), cum, t)
