"""Causal, streaming signal filters: a Butterworth low-pass in second-order sections and a
running median.

Both are thin typed wrappers that carry their state across chunks, so that feeding a
signal chunk by chunk (of any sizes, down to one sample) gives exactly the output of one
call on the whole signal. The filter design and the recursion are scipy's
(:func:`scipy.signal.butter` with ``output='sos'``, :func:`scipy.signal.sosfilt` with a
carried ``zi``); only the state bookkeeping lives here.

Signals are arrays of shape ``(n_samples,)`` or ``(n_samples, n_channels)``; time runs
along axis 0.

References
----------
Thesis, section "Exercise Rate Estimation Using the Measurement of TA", subsection
"Real-time Estimation of Exercise Rate": the accelerometer channels are "filtered using
Butter-worth filter of order 8 and a Median filter of order 5".
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import scipy.signal as sps
from numpy.typing import ArrayLike, NDArray

from cardiopace.science._checks import check_positive
from cardiopace.science.errors import InvalidInputError

__all__ = [
    "CausalMedianFilter",
    "SosFilter",
    "butter_lowpass_sos",
    "causal_median",
]


def _check_int(value: object, name: str, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise InvalidInputError(f"{name} must be an integer >= {lo}, got {value!r}")
    v = int(value)
    if v < lo:
        raise InvalidInputError(f"{name} must be an integer >= {lo}, got {v}")
    return v


def _as_samples(x: ArrayLike, name: str, n_channels: int) -> tuple[NDArray[np.float64], bool]:
    """Return ``x`` as a finite ``(n, n_channels)`` float array and whether it was 1-D."""
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be numeric, got {type(x).__name__}") from exc
    was_1d = arr.ndim == 1
    if was_1d:
        arr = arr.reshape(-1, 1)
    if arr.ndim != 2 or arr.shape[1] != n_channels:
        raise InvalidInputError(
            f"{name} must have shape (n_samples, {n_channels})"
            + (" or (n_samples,)" if n_channels == 1 else "")
            + f", got {np.shape(x)}"
        )
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} must be finite")
    return arr, was_1d and n_channels == 1


def butter_lowpass_sos(cutoff_hz: float, fs: float, order: int = 8) -> NDArray[np.float64]:
    """Design a digital Butterworth low-pass filter as second-order sections.

    Parameters
    ----------
    cutoff_hz : float, Hz
        -3 dB frequency; must satisfy ``0 < cutoff_hz < fs / 2``.
    fs : float, Hz
        Sampling frequency, > 0.
    order : int
        Filter order, >= 1 (the thesis uses 8).

    Returns
    -------
    sos : ndarray, shape (ceil(order / 2), 6)
        Second-order sections for :func:`scipy.signal.sosfilt` or :class:`SosFilter`.

    References
    ----------
    Thesis, section "Exercise Rate Estimation Using the Measurement of TA" (order 8; the
    cut-off is not given there). SOS rather than transfer-function coefficients because an
    8th-order low-pass at a few Hz and 50 Hz has poles close to z = 1, where the direct
    form loses precision (:func:`scipy.signal.butter` documentation).

    Examples
    --------
    >>> sos = butter_lowpass_sos(4.2, 50.0)
    >>> sos.shape
    (4, 6)
    """
    fs = check_positive(fs, "fs", unit="Hz")
    cutoff = check_positive(cutoff_hz, "cutoff_hz", unit="Hz")
    if cutoff >= fs / 2:
        raise InvalidInputError(
            f"cutoff_hz must satisfy 0 < cutoff_hz < fs/2 = {fs / 2} Hz, got {cutoff}"
        )
    n = _check_int(order, "order", 1)
    sos: NDArray[np.float64] = np.asarray(
        sps.butter(n, cutoff, btype="lowpass", output="sos", fs=fs), dtype=np.float64
    )
    return sos


class SosFilter:
    """A causal IIR filter in second-order sections whose state carries across chunks.

    Parameters
    ----------
    sos : array_like, shape (n_sections, 6)
        Second-order sections (e.g. from :func:`butter_lowpass_sos`).
    n_channels : int
        Number of channels filtered independently (columns of the input), >= 1.
    init : {'first_sample', 'zero'}
        Initial state. ``'first_sample'`` (default) starts in the steady state of a
        signal that had been constant at the first sample's value
        (:func:`scipy.signal.sosfilt_zi` scaled per channel), so that a DC offset such as
        gravity does not ring through the filter at start-up. ``'zero'`` starts at rest.

    Notes
    -----
    The output equals ``scipy.signal.sosfilt(sos, x, axis=0, zi=zi0)`` on the whole signal
    with ``zi0 = sosfilt_zi(sos)[:, :, None] * x[0]`` (or zeros), whatever the chunking.
    """

    def __init__(
        self,
        sos: ArrayLike,
        n_channels: int = 1,
        *,
        init: Literal["first_sample", "zero"] = "first_sample",
    ) -> None:
        arr = np.asarray(sos, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != 6 or arr.shape[0] < 1:
            raise InvalidInputError(f"sos must have shape (n_sections, 6), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise InvalidInputError("sos must be finite")
        if init not in ("first_sample", "zero"):
            raise InvalidInputError(f"init must be 'first_sample' or 'zero', got {init!r}")
        self._sos = arr
        self._n_channels = _check_int(n_channels, "n_channels", 1)
        self._init = init
        self._zi_unit: NDArray[np.float64] = np.asarray(sps.sosfilt_zi(arr), dtype=np.float64)
        self._zi: NDArray[np.float64] | None = None

    @property
    def n_channels(self) -> int:
        """Number of channels."""
        return self._n_channels

    def reset(self) -> None:
        """Forget the state: the next sample is treated as the first."""
        self._zi = None

    def prime(self, level: ArrayLike) -> None:
        """Start in the steady state of a signal that had been constant at ``level``.

        Parameters
        ----------
        level : array_like, shape (n_channels,)
            Per-channel value of the assumed constant past, finite. Overrides ``init``.
        """
        lv = np.asarray(level, dtype=np.float64).reshape(-1)
        if lv.shape != (self._n_channels,) or not np.all(np.isfinite(lv)):
            raise InvalidInputError(
                f"level must be {self._n_channels} finite numbers, got shape {lv.shape}"
            )
        self._zi = self._zi_unit[:, :, None] * lv[None, None, :]

    def process(self, x: ArrayLike) -> NDArray[np.float64]:
        """Filter the next chunk of samples.

        Parameters
        ----------
        x : array_like, shape (n, n_channels) or (n,) when n_channels == 1
            The next ``n`` samples (``n`` may be 0), finite.

        Returns
        -------
        y : ndarray, same shape as ``x``
            Filtered samples.
        """
        arr, was_1d = _as_samples(x, "x", self._n_channels)
        if arr.shape[0] == 0:
            return arr.reshape(-1) if was_1d else arr
        if self._zi is None:
            if self._init == "first_sample":
                self._zi = self._zi_unit[:, :, None] * arr[0][None, None, :]
            else:
                self._zi = np.zeros((self._sos.shape[0], 2, self._n_channels))
        y, zf = sps.sosfilt(self._sos, arr, axis=0, zi=self._zi)
        self._zi = np.asarray(zf, dtype=np.float64)
        out = np.asarray(y, dtype=np.float64)
        return out.reshape(-1) if was_1d else out


class CausalMedianFilter:
    """A running median over the last ``kernel_size`` samples, state carried across chunks.

    Parameters
    ----------
    kernel_size : int
        Number of samples in the window (the current one and ``kernel_size - 1`` before
        it), >= 1. The thesis's "median filter of order 5" is ``kernel_size=5``.
    n_channels : int
        Number of channels filtered independently, >= 1.

    Notes
    -----
    Causal, so the output lags by ``(kernel_size - 1) / 2`` samples compared with the
    centred :func:`scipy.signal.medfilt`: for ``n >= kernel_size - 1``,
    ``y[n] == medfilt(x, kernel_size)[n - (kernel_size - 1) // 2]`` (odd sizes). Before
    ``kernel_size - 1`` samples have been seen the window is padded with the first sample
    (edge replication), never with zeros, so that an offset does not make a spike.
    """

    def __init__(self, kernel_size: int, n_channels: int = 1) -> None:
        self._k = _check_int(kernel_size, "kernel_size", 1)
        self._n_channels = _check_int(n_channels, "n_channels", 1)
        self._tail: NDArray[np.float64] | None = None

    @property
    def kernel_size(self) -> int:
        """Window length, samples."""
        return self._k

    def reset(self) -> None:
        """Forget the history: the next sample is treated as the first."""
        self._tail = None

    def process(self, x: ArrayLike) -> NDArray[np.float64]:
        """Filter the next chunk of samples.

        Parameters
        ----------
        x : array_like, shape (n, n_channels) or (n,) when n_channels == 1
            The next ``n`` samples (``n`` may be 0), finite.

        Returns
        -------
        y : ndarray, same shape as ``x``
            ``y[i]`` is the median of the last ``kernel_size`` input samples up to ``x[i]``.
        """
        arr, was_1d = _as_samples(x, "x", self._n_channels)
        n = arr.shape[0]
        if n == 0:
            return arr.reshape(-1) if was_1d else arr
        if self._k == 1:
            out = arr.copy()
            return out.reshape(-1) if was_1d else out
        if self._tail is None:
            self._tail = np.repeat(arr[:1], self._k - 1, axis=0)
        ext = np.concatenate([self._tail, arr], axis=0)
        windows = np.lib.stride_tricks.sliding_window_view(ext, self._k, axis=0)
        out = np.asarray(np.median(windows, axis=-1), dtype=np.float64)
        self._tail = ext[-(self._k - 1) :].copy()
        return out.reshape(-1) if was_1d else out


def causal_median(x: ArrayLike, kernel_size: int) -> NDArray[np.float64]:
    """Causal running median of a whole signal (batch form of :class:`CausalMedianFilter`).

    Parameters
    ----------
    x : array_like, shape (n,) or (n, n_channels)
        Finite samples; time along axis 0.
    kernel_size : int
        Window length, samples, >= 1.

    Returns
    -------
    y : ndarray, same shape as ``x``
    """
    arr = np.asarray(x, dtype=np.float64)
    n_channels = 1 if arr.ndim == 1 else (arr.shape[1] if arr.ndim == 2 else 0)
    if n_channels < 1:
        raise InvalidInputError(
            f"x must have shape (n_samples,) or (n_samples, n_channels), got {arr.shape}"
        )
    return CausalMedianFilter(kernel_size, n_channels).process(arr)
