"""Synthetic 3-axis accelerometer signals of rhythmic exercise and of rest.

A thigh-mounted accelerometer during cycling, rowing or walking sees a periodic
acceleration whose period is the movement period (one pedal revolution, one stroke, one
stride of the instrumented leg), so the fundamental here *is* the cadence; harmonics shape
the waveform. The generator:

1. integrates the phase from the instantaneous cadence, ``phase[n] = 2π Σ_{m<n} f[m] / fs``,
   so that constant cadences, steps and ramps are all physically right (no phase jumps);
2. builds a body-frame signal: on each body axis ``b`` a sum of harmonics
   ``gain[b] · amplitude · Σ_k h[k] sin(k·phase + φ[b, k])`` with phases ``φ`` drawn
   uniformly at random;
3. rotates it into the sensor frame by a rotation matrix (uniformly random by default), so
   that which sensor axis carries the movement is not known in advance;
4. adds gravity (a constant vector, ``gravity`` m/s² along the body z axis before the
   rotation) and white Gaussian noise at a given SNR.

The SNR is defined on the rhythmic part only (gravity, a constant, is not signal):
``SNR_dB = 10 log10(P_signal / P_noise)`` with ``P_signal`` the mean over samples of the
squared norm of the rhythmic 3-vector and ``P_noise = 3 σ²`` for i.i.d. noise of variance
``σ²`` on each axis. The SNR is over the full band 0 .. fs/2; a low-pass estimator sees a
better in-band SNR.

The rest generator has no rhythmic part: gravity whose direction wanders slowly (posture
drift: a few random low-frequency sinusoids in two tilt angles) plus white noise.

Everything is drawn from the :class:`numpy.random.Generator` passed in, so a seed gives
the same signal on every run. Acceleration is in m/s².

References
----------
Thesis, section "Exercise Rate Estimation Using the Measurement of TA" (thigh-mounted
3-axis accelerometer at 50 Hz; the movement shows on one axis or another depending on
the exercise).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cardiopace.science._checks import as_1d_finite, check_positive, check_range
from cardiopace.science.errors import InvalidInputError

__all__ = [
    "DEFAULT_AXIS_GAINS",
    "DEFAULT_HARMONICS",
    "GRAVITY",
    "AccRecording",
    "cadence_constant",
    "cadence_ramp",
    "cadence_steps",
    "random_rotation",
    "synth_rest_acc",
    "synth_rhythmic_acc",
]

DEFAULT_HARMONICS: tuple[float, ...] = (1.0, 0.5, 0.25)
"""Relative amplitudes of the fundamental, 2nd and 3rd harmonic (fundamental-dominant)."""

DEFAULT_AXIS_GAINS: tuple[float, float, float] = (1.0, 0.4, 0.2)
"""Relative amplitude of the movement on the body x, y, z axes (mostly one plane)."""

GRAVITY: float = 9.80665
"""Standard gravity, m/s²."""


@dataclass(frozen=True, slots=True)
class AccRecording:
    """A synthetic accelerometer recording and the truth it was made from.

    Attributes
    ----------
    acc : ndarray, shape (n, 3), m/s²
        Sensor-frame acceleration (x, y, z).
    cadence_hz : ndarray, shape (n,), Hz
        True instantaneous cadence at each sample (0 at rest).
    fs : float, Hz
        Sampling frequency.
    rotation : ndarray, shape (3, 3)
        Body-to-sensor rotation used (``acc_sensor = rotation @ acc_body``).
    """

    acc: NDArray[np.float64]
    cadence_hz: NDArray[np.float64]
    fs: float
    rotation: NDArray[np.float64]

    @property
    def t(self) -> NDArray[np.float64]:
        """Sample times from the first sample, s."""
        return np.arange(self.acc.shape[0]) / self.fs


def _n_samples(duration_s: float, fs: float) -> int:
    duration = check_positive(duration_s, "duration_s", unit="s")
    fs = check_positive(fs, "fs", unit="Hz")
    return max(1, round(duration * fs))


def cadence_constant(f_hz: float, duration_s: float, fs: float) -> NDArray[np.float64]:
    """A constant cadence trajectory.

    Parameters
    ----------
    f_hz : float, Hz
        Cadence, >= 0 (0 means no movement).
    duration_s : float, s
        Length, > 0.
    fs : float, Hz
        Sampling frequency, > 0.

    Returns
    -------
    cadence : ndarray, shape (round(duration_s * fs),), Hz
    """
    f = check_range(f_hz, "f_hz", 0.0, float("inf"), unit="Hz")
    return np.full(_n_samples(duration_s, fs), f)


def cadence_steps(
    levels_hz: Sequence[float], segment_s: float | Sequence[float], fs: float
) -> NDArray[np.float64]:
    """A piecewise-constant cadence trajectory (steps).

    Parameters
    ----------
    levels_hz : sequence of float, Hz
        Cadence of each segment, each >= 0.
    segment_s : float or sequence of float, s
        Duration of every segment, or of each segment (same length as ``levels_hz``).
    fs : float, Hz
        Sampling frequency, > 0.

    Returns
    -------
    cadence : ndarray, Hz
        Concatenated segments, ``round(segment_s[i] * fs)`` samples each.
    """
    levels = as_1d_finite(levels_hz, "levels_hz", min_len=1)
    if np.any(levels < 0):
        raise InvalidInputError("levels_hz must all be >= 0 Hz")
    if np.ndim(segment_s) not in (0, 1) or np.size(segment_s) not in (1, levels.size):
        raise InvalidInputError(
            f"segment_s must be a number or have {levels.size} entries, got {segment_s!r}"
        )
    durations = np.broadcast_to(np.asarray(segment_s, dtype=np.float64), levels.shape)
    parts = [cadence_constant(f, d, fs) for f, d in zip(levels, durations, strict=True)]
    return np.concatenate(parts)


def cadence_ramp(
    f_start_hz: float, f_end_hz: float, duration_s: float, fs: float
) -> NDArray[np.float64]:
    """A linear cadence ramp from ``f_start_hz`` to ``f_end_hz``.

    Parameters
    ----------
    f_start_hz, f_end_hz : float, Hz
        Cadence at the first and the last sample, each >= 0.
    duration_s : float, s
        Length, > 0.
    fs : float, Hz
        Sampling frequency, > 0.

    Returns
    -------
    cadence : ndarray, Hz
    """
    f0 = check_range(f_start_hz, "f_start_hz", 0.0, float("inf"), unit="Hz")
    f1 = check_range(f_end_hz, "f_end_hz", 0.0, float("inf"), unit="Hz")
    return np.linspace(f0, f1, _n_samples(duration_s, fs))


def random_rotation(rng: np.random.Generator) -> NDArray[np.float64]:
    """A rotation matrix drawn uniformly (Haar measure) from SO(3).

    Parameters
    ----------
    rng : numpy.random.Generator

    Returns
    -------
    r : ndarray, shape (3, 3)
        Orthogonal with determinant +1.

    References
    ----------
    F. Mezzadri, "How to generate random matrices from the classical compact groups",
    Notices of the AMS 54 (2007) 592-604: QR of a Gaussian matrix with the sign of R's
    diagonal moved into Q.
    """
    z = rng.standard_normal((3, 3))
    q, r = np.linalg.qr(z)
    q = q * np.sign(np.diag(r))[None, :]
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return np.asarray(q, dtype=np.float64)


def _rotation_arg(
    rotation: Literal["random"] | ArrayLike | None, rng: np.random.Generator
) -> NDArray[np.float64]:
    if rotation is None:
        return np.eye(3)
    if isinstance(rotation, str):
        if rotation != "random":
            raise InvalidInputError(
                f"rotation must be 'random', None or a 3x3 matrix, got {rotation!r}"
            )
        return random_rotation(rng)
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise InvalidInputError(f"rotation must be a finite 3x3 matrix, got shape {r.shape}")
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-9):
        raise InvalidInputError("rotation must be orthogonal (rotation @ rotation.T == I)")
    return r


def _add_noise(
    acc: NDArray[np.float64], noise_sd: float, rng: np.random.Generator
) -> NDArray[np.float64]:
    if noise_sd > 0:
        acc = acc + noise_sd * rng.standard_normal(acc.shape)
    return acc


def _check_rhythm(
    cadence_hz: ArrayLike, fs: float, harmonics: Sequence[float], axis_gains: Sequence[float]
) -> tuple[NDArray[np.float64], float, NDArray[np.float64], NDArray[np.float64]]:
    """Checked cadence (Hz), ``fs`` (Hz), harmonic amplitudes and axis gains."""
    f = as_1d_finite(cadence_hz, "cadence_hz", min_len=1)
    fs = check_positive(fs, "fs", unit="Hz")
    if np.any(f < 0) or np.any(f >= fs / 2):
        raise InvalidInputError(f"cadence_hz must satisfy 0 <= cadence_hz < fs/2 = {fs / 2} Hz")
    h = as_1d_finite(harmonics, "harmonics", min_len=1)
    if np.any(h < 0) or not np.any(h > 0):
        raise InvalidInputError("harmonics must be >= 0 with at least one > 0")
    g = as_1d_finite(axis_gains, "axis_gains", min_len=3)
    if g.size != 3 or np.any(g < 0) or not np.any(g > 0):
        raise InvalidInputError("axis_gains must be 3 numbers >= 0, not all 0")
    return f, fs, h, g


def _body_motion(
    f: NDArray[np.float64],
    fs: float,
    h: NDArray[np.float64],
    g: NDArray[np.float64],
    amp: float,
    phases: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Rhythmic acceleration on the body axes, ``(n, 3)``, m/s² (before rotation)."""
    # Exclusive cumulative sum: the phase at sample 0 is 0, and the phase advance over a
    # sample uses that sample's cadence, so steps and ramps need no phase bookkeeping.
    phase = 2.0 * np.pi * np.concatenate([[0.0], np.cumsum(f[:-1])]) / fs
    k = np.arange(1, h.size + 1, dtype=np.float64)
    # body[n, b] = g[b] * amp * sum_k h[k] sin(k phase[n] + phases[b, k])
    arg = phase[:, None, None] * k[None, None, :] + phases[None, :, :]
    body: NDArray[np.float64] = amp * g[None, :] * np.einsum("nbk,k->nb", np.sin(arg), h)
    return body


def synth_rhythmic_acc(
    cadence_hz: ArrayLike,
    fs: float,
    rng: np.random.Generator,
    *,
    harmonics: Sequence[float] = DEFAULT_HARMONICS,
    axis_gains: Sequence[float] = DEFAULT_AXIS_GAINS,
    amplitude: float = 2.0,
    rotation: Literal["random"] | ArrayLike | None = "random",
    snr_db: float | None = 10.0,
    gravity: float = GRAVITY,
) -> AccRecording:
    """Synthesise a 3-axis accelerometer recording of a rhythmic movement.

    Parameters
    ----------
    cadence_hz : array_like, shape (n,), Hz
        Instantaneous cadence at each sample (the movement frequency), each >= 0 and
        below ``fs / 2``. Build it with :func:`cadence_constant`, :func:`cadence_steps`,
        :func:`cadence_ramp` or by hand. Where it is 0 the limb holds still (the phase
        stops; the signal holds its value).
    fs : float, Hz
        Sampling frequency, > 0 (the thesis's sensor: 50 Hz).
    rng : numpy.random.Generator
        Source of the harmonic phases, the rotation and the noise.
    harmonics : sequence of float
        Relative amplitudes ``h[k]`` of harmonic ``k + 1`` (``h[0]`` is the fundamental,
        at the cadence), each >= 0, at least one > 0.
    axis_gains : sequence of 3 float
        Relative amplitude of the movement on each body axis, each >= 0, not all 0.
        ``(1, 0, 0)`` puts it on one body axis only.
    amplitude : float, m/s²
        Scale of the rhythmic acceleration, > 0.
    rotation : 'random', None or array_like (3, 3)
        Body-to-sensor rotation: uniformly random (drawn from ``rng``), identity, or the
        given orthogonal matrix (a permutation matrix moves the movement onto x, y or z).
    snr_db : float or None, dB
        Ratio of the rhythmic power to the white-noise power over the full band (see the
        module docstring), or None for no noise.
    gravity : float, m/s²
        Magnitude of the constant gravity vector (body z before rotation), >= 0.

    Returns
    -------
    AccRecording
        ``acc`` of shape (n, 3), the true ``cadence_hz`` and the ``rotation`` used.

    Notes
    -----
    Draw order from ``rng``: phases, then rotation (if random), then noise; so two calls
    with equal seeds and equal arguments except ``rotation`` (both explicit) share the
    phases and the noise.
    """
    f, fs, h, g = _check_rhythm(cadence_hz, fs, harmonics, axis_gains)
    amp = check_positive(amplitude, "amplitude", unit="m/s^2")
    grav = check_range(gravity, "gravity", 0.0, float("inf"), unit="m/s^2")
    if snr_db is not None:
        check_range(snr_db, "snr_db", -60.0, 200.0, unit="dB")

    phases = rng.uniform(0.0, 2.0 * np.pi, size=(3, h.size))
    rot = _rotation_arg(rotation, rng)
    rhythmic = _body_motion(f, fs, h, g, amp, phases) @ rot.T

    acc = rhythmic + grav * rot[:, 2][None, :]
    if snr_db is not None:
        p_signal = float(np.mean(np.sum(rhythmic**2, axis=1)))
        noise_sd = float(np.sqrt(p_signal / (3.0 * 10.0 ** (snr_db / 10.0))))
        acc = _add_noise(acc, noise_sd, rng)
    return AccRecording(acc=acc, cadence_hz=f.copy(), fs=fs, rotation=rot)


def synth_rest_acc(
    n_samples: int,
    fs: float,
    rng: np.random.Generator,
    *,
    noise_sd: float = 0.05,
    drift_deg: float = 10.0,
    drift_max_hz: float = 0.05,
    rotation: Literal["random"] | ArrayLike | None = "random",
    gravity: float = GRAVITY,
) -> AccRecording:
    """Synthesise a 3-axis accelerometer recording at rest (no rhythmic movement).

    Parameters
    ----------
    n_samples : int
        Number of samples, >= 1.
    fs : float, Hz
        Sampling frequency, > 0.
    rng : numpy.random.Generator
        Source of the drift, the rotation and the noise.
    noise_sd : float, m/s²
        Standard deviation of the white noise on each axis, >= 0.
    drift_deg : float, degrees
        Amplitude of the slow tilt of the limb (posture drift) about two body axes, >= 0.
    drift_max_hz : float, Hz
        Highest frequency in the drift (three random sinusoids per tilt angle with
        frequencies uniform in ``[drift_max_hz / 10, drift_max_hz]``), > 0.
    rotation : 'random', None or array_like (3, 3)
        Body-to-sensor rotation, as in :func:`synth_rhythmic_acc`.
    gravity : float, m/s²
        Magnitude of gravity, >= 0.

    Returns
    -------
    AccRecording
        ``cadence_hz`` is all zeros.
    """
    if isinstance(n_samples, bool) or not isinstance(n_samples, int | np.integer):
        raise InvalidInputError(f"n_samples must be an integer >= 1, got {n_samples!r}")
    n = int(n_samples)
    if n < 1:
        raise InvalidInputError(f"n_samples must be an integer >= 1, got {n}")
    fs = check_positive(fs, "fs", unit="Hz")
    sd = check_range(noise_sd, "noise_sd", 0.0, float("inf"), unit="m/s^2")
    drift = check_range(drift_deg, "drift_deg", 0.0, 90.0, unit="deg")
    fmax = check_positive(drift_max_hz, "drift_max_hz", unit="Hz")
    grav = check_range(gravity, "gravity", 0.0, float("inf"), unit="m/s^2")

    t = np.arange(n) / fs
    freqs = rng.uniform(fmax / 10.0, fmax, size=(2, 3))
    ph = rng.uniform(0.0, 2.0 * np.pi, size=(2, 3))
    rot = _rotation_arg(rotation, rng)
    # Two tilt angles, each a sum of three slow sinusoids scaled to about +-drift_deg.
    ang = np.deg2rad(drift) / 3.0 * np.sin(2 * np.pi * freqs[None, :, :] * t[:, None, None] + ph)
    a = ang.sum(axis=2)
    ax, ay = a[:, 0], a[:, 1]
    # Gravity (0, 0, g) in a body frame tilted by ax about x then ay about y.
    body = grav * np.stack([np.sin(ay) * np.cos(ax), -np.sin(ax), np.cos(ay) * np.cos(ax)], axis=1)
    acc = _add_noise(body @ rot.T, sd, rng)
    return AccRecording(acc=acc, cadence_hz=np.zeros(n), fs=fs, rotation=rot)
