"""Multi-input Hammerstein models: simulation and streaming.

Model. Each input ``u_i`` goes through its own static nonlinearity ``f_i``, then through
its own linear block ``B_i(z)/F_i(z)`` (delay ``nk_i`` = the leading zeros of ``B_i``);
the block outputs are summed::

    w_i[t] = f_i(u_i[t]),     y[t] = sum_i  B_i(q) / F_i(q)  w_i[t]

with ``B_i`` and ``F_i`` polynomials in the delay operator ``q^-1`` (written ``z^-1`` in
the thesis's tables; the two are read as the same operator here) and ``F_i`` monic.

Correspondence with MATLAB's System Identification Toolbox: this is an ``idnlhw`` model
with an input nonlinearity per channel, no output nonlinearity (``unitgain``) and an
output-error linear block per input (``idnlhw`` orders ``[nb nf nk]``). The two
nonlinearities are the toolbox's

- ``sigmoidnet`` with one input and ``NonlinearSubspace = LinearSubspace = 1``
  (:class:`SigmoidNet`): ``f(x) = (x - r) L + sum_k a_k s((x - r) b_k + c_k) + d`` with
  ``s(z) = 1 / (1 + exp(-z))``;
- ``pwlinear`` (:class:`PiecewiseLinear`): breakpoints ``(x_k, y_k)``, MATLAB's 2-by-r
  ``BreakPoints``, linear between them and extrapolated with the end segments.

There is no maintained Python equivalent of MATLAB's ``idnlhw`` (nor of its ``pem``
refinement), so this module is written by hand: :func:`scipy.signal.lfilter` (with
:func:`scipy.signal.lfiltic` for a steady initial state) runs the linear blocks in batch,
an observer-canonical state-space realisation of each block runs them one sample at a
time (:class:`HammersteinStream`).

Identification is in :mod:`cardiopace.science.hammerstein_fit`.

References
----------
Thesis, section "Hammerstein System" (chapter "Materials and Methods", Eqs. "Eq4"-"Eq6")
and section "System Identification for Δ%VO2" (chapter "Estimation and Control of Oxygen
Consumption"). L. Ljung, *System Identification: Theory for the User*, 2nd ed., Prentice
Hall 1999, sections 5.7 (block-oriented models) and 10.2 (output-error minimisation).
MathWorks, System Identification Toolbox documentation: ``idnlhw``, ``sigmoidnet``,
``pwlinear``, ``pem``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import pairwise

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.signal import lfilter, lfiltic
from scipy.special import expit

from cardiopace.science._checks import check_positive
from cardiopace.science.errors import InvalidInputError

__all__ = [
    "HammersteinModel",
    "HammersteinStream",
    "LinearBlock",
    "Nonlinearity",
    "PiecewiseLinear",
    "SigmoidNet",
]

_STABILITY_MARGIN = 1.0 - 1e-9
"""A pole radius at or above this counts as unstable."""


def _finite_tuple(values: object, name: str, *, min_len: int = 0) -> tuple[float, ...]:
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a sequence of numbers, got {values!r}") from exc
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise InvalidInputError(f"{name} must be 1-D, got shape {arr.shape}")
    if arr.size < min_len:
        raise InvalidInputError(f"{name} needs at least {min_len} values, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} must be finite, got {arr.tolist()}")
    return tuple(float(v) for v in arr)


def _finite_float(value: object, name: str) -> float:
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(v):
        raise InvalidInputError(f"{name} must be finite, got {v}")
    return v


def _as_float_array(x: ArrayLike, name: str) -> NDArray[np.float64]:
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be numeric, got {type(x).__name__}") from exc
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} must be finite")
    return arr


# --------------------------------------------------------------------------------------
# Static nonlinearities
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SigmoidNet:
    """MATLAB ``sigmoidnet`` with one input (``NonlinearSubspace = LinearSubspace = 1``).

    ``f(x) = (x - r) L + sum_k a_k / (1 + exp(-((x - r) b_k + c_k))) + d``

    Attributes
    ----------
    mean : float
        Regressor mean ``r`` (unit of the input).
    linear : float
        Linear coefficient ``L``.
    dilation : tuple of float
        ``b_k``, one per unit.
    translation : tuple of float
        ``c_k``, one per unit.
    output : tuple of float
        Output coefficients ``a_k``, one per unit.
    offset : float
        Output offset ``d``.

    References
    ----------
    MathWorks, ``sigmoidnet`` (the formula above with ``P = Q = 1``); thesis Table
    "Estimated coefficient f(u)".

    Examples
    --------
    >>> f = SigmoidNet(0.0, 1.0, (1.0,), (0.0,), (2.0,), 0.5)
    >>> float(f(0.0))  # 0 * 1 + 2 * s(0) + 0.5
    1.5
    """

    mean: float
    linear: float
    dilation: tuple[float, ...]
    translation: tuple[float, ...]
    output: tuple[float, ...]
    offset: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "mean", _finite_float(self.mean, "mean"))
        object.__setattr__(self, "linear", _finite_float(self.linear, "linear"))
        object.__setattr__(self, "offset", _finite_float(self.offset, "offset"))
        for name in ("dilation", "translation", "output"):
            object.__setattr__(self, name, _finite_tuple(getattr(self, name), name))
        n = len(self.dilation)
        if len(self.translation) != n or len(self.output) != n:
            raise InvalidInputError(
                "dilation, translation and output must have one value per unit, got "
                f"lengths {n}, {len(self.translation)}, {len(self.output)}"
            )

    @property
    def units(self) -> int:
        """Number of sigmoid units ``r``."""
        return len(self.dilation)

    def _z(self, x: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        xa = _as_float_array(x, "x")
        dx = xa - self.mean
        z = dx[..., None] * np.asarray(self.dilation) + np.asarray(self.translation)
        return dx, z

    def __call__(self, x: ArrayLike) -> NDArray[np.float64]:
        """Evaluate ``f`` elementwise; the result has the shape of ``x``."""
        dx, z = self._z(x)
        s = expit(z) @ np.asarray(self.output) if self.units else np.zeros_like(dx)
        return np.asarray(dx * self.linear + s + self.offset, dtype=np.float64)

    def derivative(self, x: ArrayLike) -> NDArray[np.float64]:
        """``df/dx`` elementwise: ``L + sum_k a_k b_k s_k (1 - s_k)``."""
        dx, z = self._z(x)
        if not self.units:
            return np.full_like(dx, self.linear)
        s = expit(z)
        w = np.asarray(self.output) * np.asarray(self.dilation)
        return np.asarray(self.linear + (s * (1.0 - s)) @ w, dtype=np.float64)


@dataclass(frozen=True, slots=True)
class PiecewiseLinear:
    """MATLAB ``pwlinear``: breakpoints ``(x_k, y_k)``, linear extrapolation at both ends.

    Attributes
    ----------
    x : tuple of float
        Breakpoint abscissae, strictly increasing (unit of the input); at least 2.
    y : tuple of float
        Values at the breakpoints (unit of the output).

    References
    ----------
    MathWorks, ``pwlinear`` (``BreakPoints`` is the 2-by-r array ``[x; y]``); thesis
    Table "Estimated coefficient f(u)".

    Examples
    --------
    >>> f = PiecewiseLinear((0.0, 1.0, 2.0), (0.0, 1.0, 3.0))
    >>> f([-1.0, 0.5, 1.5, 3.0]).tolist()  # extrapolated with the end segments
    [-1.0, 0.5, 2.0, 5.0]
    """

    x: tuple[float, ...]
    y: tuple[float, ...]

    def __post_init__(self) -> None:
        xs = _finite_tuple(self.x, "x", min_len=2)
        ys = _finite_tuple(self.y, "y", min_len=2)
        if len(xs) != len(ys):
            raise InvalidInputError(
                f"x and y must have one value per breakpoint, got lengths {len(xs)}, {len(ys)}"
            )
        if not all(b > a for a, b in pairwise(xs)):
            raise InvalidInputError(f"x (breakpoints) must be strictly increasing, got {xs}")
        object.__setattr__(self, "x", xs)
        object.__setattr__(self, "y", ys)

    @property
    def units(self) -> int:
        """Number of breakpoints ``r``."""
        return len(self.x)

    def _slopes(self) -> NDArray[np.float64]:
        return np.diff(np.asarray(self.y)) / np.diff(np.asarray(self.x))

    def _segment(self, xa: NDArray[np.float64]) -> NDArray[np.intp]:
        # segment k spans [x_k, x_{k+1}); points beyond either end use the end segments
        return np.clip(np.searchsorted(np.asarray(self.x), xa, side="right") - 1, 0, self.units - 2)

    def __call__(self, x: ArrayLike) -> NDArray[np.float64]:
        """Evaluate ``f`` elementwise; the result has the shape of ``x``."""
        xa = _as_float_array(x, "x")
        k = self._segment(xa)
        xs, ys = np.asarray(self.x), np.asarray(self.y)
        return np.asarray(ys[k] + self._slopes()[k] * (xa - xs[k]), dtype=np.float64)

    def derivative(self, x: ArrayLike) -> NDArray[np.float64]:
        """``df/dx`` elementwise (at a breakpoint, the slope of the segment to its right)."""
        xa = _as_float_array(x, "x")
        return np.asarray(self._slopes()[self._segment(xa)], dtype=np.float64)


Nonlinearity = SigmoidNet | PiecewiseLinear


# --------------------------------------------------------------------------------------
# Linear blocks
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class LinearBlock:
    """``B(z) / F(z)``, coefficients in powers of ``z^-1`` starting at ``z^0``.

    Attributes
    ----------
    b : tuple of float
        ``(b_0, b_1, ...)``; the delay ``nk`` is the number of leading zeros.
    f : tuple of float
        ``(1, f_1, ..., f_nf)``: monic.

    Examples
    --------
    >>> LinearBlock((0.0, 1.0), (1.0, -0.5)).dc_gain()  # z^-1 / (1 - 0.5 z^-1) at z = 1
    2.0
    """

    b: tuple[float, ...]
    f: tuple[float, ...]

    def __post_init__(self) -> None:
        bs = _finite_tuple(self.b, "b", min_len=1)
        fs = _finite_tuple(self.f, "f", min_len=1)
        if fs[0] != 1.0:
            raise InvalidInputError(f"f must be monic (f[0] == 1), got f[0] = {fs[0]}")
        if not any(bs):
            raise InvalidInputError("b must have at least one non-zero coefficient")
        object.__setattr__(self, "b", bs)
        object.__setattr__(self, "f", fs)

    @property
    def nk(self) -> int:
        """Input delay in samples: the number of leading zeros of ``b``."""
        return next(i for i, v in enumerate(self.b) if v != 0.0)

    @property
    def order(self) -> int:
        """State dimension of the realisation: ``max(len(b), len(f)) - 1``."""
        return max(len(self.b), len(self.f)) - 1

    def dc_gain(self) -> float:
        """``G(1) = B(1) / F(1)``; ``inf`` (signed) when ``F(1) == 0``."""
        num, den = math.fsum(self.b), math.fsum(self.f)
        if den == 0.0:
            return math.copysign(math.inf, num)
        return num / den

    def poles(self) -> NDArray[np.complex128]:
        """Roots of ``z^nf + f_1 z^(nf-1) + ... + f_nf``."""
        return np.roots(np.asarray(self.f)).astype(np.complex128)

    def is_stable(self) -> bool:
        """All poles strictly inside the unit circle."""
        p = self.poles()
        return bool(p.size == 0 or np.max(np.abs(p)) < _STABILITY_MARGIN)

    def state_space(
        self,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], float]:
        """Observer-canonical realisation ``x+ = A x + B w``, ``y = C x + D w``.

        This is the state of the transposed direct form II, so ``x`` is the ``zi`` of
        :func:`scipy.signal.lfilter` for the same ``(b, f)``.
        """
        n = self.order
        bb = np.zeros(n + 1)
        ff = np.zeros(n + 1)
        bb[: len(self.b)] = self.b
        ff[: len(self.f)] = self.f
        a_mat = np.zeros((n, n))
        if n:
            a_mat[:, 0] = -ff[1:]
            a_mat[:-1, 1:] = np.eye(n - 1)
        b_vec = bb[1:] - ff[1:] * bb[0]
        c_vec = np.zeros(n)
        if n:
            c_vec[0] = 1.0
        return a_mat, b_vec, c_vec, float(bb[0])

    def steady_state_x(self, w: float) -> NDArray[np.float64]:
        """State of the realisation in steady state under a constant input ``w``."""
        a_mat, b_vec, _, _ = self.state_space()
        n = self.order
        if n == 0:
            return np.zeros(0)
        m = np.eye(n) - a_mat
        try:
            return np.asarray(np.linalg.solve(m, b_vec * w), dtype=np.float64)
        except np.linalg.LinAlgError as exc:
            raise InvalidInputError(
                "a steady initial state needs F(1) != 0 (no pole at z = 1)"
            ) from exc


def _steady_zi(block: LinearBlock, w: float) -> NDArray[np.float64]:
    """``zi`` for :func:`lfilter` that holds the block in steady state at input ``w``."""
    n = block.order
    if n == 0:
        return np.zeros(0)
    g = block.dc_gain()
    if not math.isfinite(g):
        raise InvalidInputError("a steady initial state needs F(1) != 0 (no pole at z = 1)")
    return np.asarray(lfiltic(block.b, block.f, np.full(n, g * w), np.full(n, w)), dtype=np.float64)


# --------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------


def _check_nonlinearity(f: object, i: int) -> None:
    if not isinstance(f, SigmoidNet | PiecewiseLinear):
        raise InvalidInputError(
            f"nonlinearities[{i}] must be a SigmoidNet or a PiecewiseLinear, got {type(f).__name__}"
        )


@dataclass(frozen=True, slots=True)
class HammersteinModel:
    """A multi-input single-output Hammerstein model ``y = sum_i B_i/F_i f_i(u_i)``.

    Attributes
    ----------
    nonlinearities : tuple of SigmoidNet or PiecewiseLinear
        ``f_i``, one per input.
    blocks : tuple of LinearBlock
        ``B_i / F_i``, one per input.
    input_names : tuple of str
        One name per input (e.g. ``("er_hz", "d_resp", "d_pct_hrmax")``).
    ts : float, s
        Sample time.

    References
    ----------
    Thesis, section "Hammerstein System", Eqs. "Eq4" and "Eq5".
    """

    nonlinearities: tuple[Nonlinearity, ...]
    blocks: tuple[LinearBlock, ...]
    input_names: tuple[str, ...]
    ts: float = 10.0

    def __post_init__(self) -> None:
        nls = tuple(self.nonlinearities)
        blocks = tuple(self.blocks)
        names = tuple(self.input_names)
        if not nls:
            raise InvalidInputError("nonlinearities must hold at least one input")
        if len(blocks) != len(nls) or len(names) != len(nls):
            raise InvalidInputError(
                "nonlinearities, blocks and input_names must have one entry per input, got "
                f"lengths {len(nls)}, {len(blocks)}, {len(names)}"
            )
        for i, f in enumerate(nls):
            _check_nonlinearity(f, i)
        for i, blk in enumerate(blocks):
            if not isinstance(blk, LinearBlock):
                raise InvalidInputError(
                    f"blocks[{i}] must be a LinearBlock, got {type(blk).__name__}"
                )
        if len(set(names)) != len(names) or not all(isinstance(n, str) for n in names):
            raise InvalidInputError(f"input_names must be distinct strings, got {names!r}")
        object.__setattr__(self, "nonlinearities", nls)
        object.__setattr__(self, "blocks", blocks)
        object.__setattr__(self, "input_names", names)
        object.__setattr__(self, "ts", check_positive(self.ts, "ts", unit="s"))

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return len(self.blocks)

    def _u2(self, u: ArrayLike, name: str = "u") -> NDArray[np.float64]:
        try:
            arr = np.asarray(u, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"{name} must be numeric, got {type(u).__name__}") from exc
        if arr.ndim != 2 or arr.shape[1] != self.nu:
            raise InvalidInputError(
                f"{name} must have shape (N, {self.nu}) (samples x inputs "
                f"{', '.join(self.input_names)}), got shape {arr.shape}"
            )
        if not np.all(np.isfinite(arr)):
            bad = np.argwhere(~np.isfinite(arr))[0]
            raise InvalidInputError(
                f"{name} must be finite, got {arr[bad[0], bad[1]]} at sample {int(bad[0])}, "
                f"input {self.input_names[int(bad[1])]!r}"
            )
        return arr

    def _u1(self, u: ArrayLike, name: str) -> NDArray[np.float64]:
        try:
            arr = np.asarray(u, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"{name} must be numeric, got {type(u).__name__}") from exc
        if arr.shape != (self.nu,):
            raise InvalidInputError(
                f"{name} must have shape ({self.nu},) (inputs {', '.join(self.input_names)}), "
                f"got shape {arr.shape}"
            )
        if not np.all(np.isfinite(arr)):
            raise InvalidInputError(f"{name} must be finite, got {arr.tolist()}")
        return arr

    def nonlinear_outputs(self, u: ArrayLike) -> NDArray[np.float64]:
        """``w_i = f_i(u_i)`` for ``u`` of shape ``(N, nu)``; same shape."""
        ua = self._u2(u)
        return _apply_nl(self.nonlinearities, ua)

    def simulate(self, u: ArrayLike, *, initial: ArrayLike | None = None) -> NDArray[np.float64]:
        """Free-run simulation ``y[t] = sum_i B_i/F_i f_i(u_i[t])``.

        Parameters
        ----------
        u : array_like, shape (N, nu)
            Inputs per sample, in the units of ``input_names``.
        initial : array_like, shape (nu,), optional
            A constant input ``u0``: every block starts in the steady state of a constant
            ``w_i = f_i(u0_i)`` (the subject has been at ``u0`` for a long time). When
            omitted, every block starts from the zero state.

        Returns
        -------
        ndarray, shape (N,)
            Model output (Δ%VO2, a fraction, for the VO2 presets).
        """
        ua = self._u2(u)
        u0 = None if initial is None else self._u1(initial, "initial")
        return _simulate(self.nonlinearities, self.blocks, ua, u0)

    def steady_state(self, u: ArrayLike) -> float | NDArray[np.float64]:
        """Steady-state output ``sum_i G_i(1) f_i(u_i)`` under constant inputs.

        Parameters
        ----------
        u : array_like, shape (nu,) or (M, nu)
            One constant input vector, or ``M`` of them.

        Returns
        -------
        float or ndarray of shape (M,)
        """
        arr = _as_float_array(u, "u")
        gains = np.array([blk.dc_gain() for blk in self.blocks])
        if arr.ndim == 1:
            ua = self._u1(arr, "u")
            w = np.array([float(f(ua[i])) for i, f in enumerate(self.nonlinearities)])
            return float(gains @ w)
        ua = self._u2(arr)
        return np.asarray(_apply_nl(self.nonlinearities, ua) @ gains, dtype=np.float64)

    def dc_gains(self) -> tuple[float, ...]:
        """``G_i(1)`` per input."""
        return tuple(blk.dc_gain() for blk in self.blocks)

    def is_stable(self) -> bool:
        """Every ``F_i`` has all its roots strictly inside the unit circle."""
        return all(blk.is_stable() for blk in self.blocks)

    def stream(self, *, initial: ArrayLike | None = None) -> HammersteinStream:
        """A one-sample-at-a-time runner equal to :meth:`simulate` (to rounding).

        Parameters
        ----------
        initial : array_like, shape (nu,), optional
            As in :meth:`simulate`.
        """
        u0 = None if initial is None else self._u1(initial, "initial")
        return HammersteinStream(self, u0)


def _apply_nl(nls: Sequence[Nonlinearity], ua: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.column_stack([f(ua[:, i]) for i, f in enumerate(nls)])


def _simulate(
    nls: Sequence[Nonlinearity],
    blocks: Sequence[LinearBlock],
    ua: NDArray[np.float64],
    u0: NDArray[np.float64] | None,
) -> NDArray[np.float64]:
    w = _apply_nl(nls, ua)
    y = np.zeros(ua.shape[0])
    for i, blk in enumerate(blocks):
        if u0 is None:
            y += lfilter(blk.b, blk.f, w[:, i])
        else:
            w0 = float(nls[i](u0[i]))
            y += lfilter(blk.b, blk.f, w[:, i], zi=_steady_zi(blk, w0))[0]
    return y


class HammersteinStream:
    """The model in state-space form, one sample at a time (for live use).

    Each block runs its observer-canonical realisation (:meth:`LinearBlock.state_space`);
    :meth:`step` returns ``y[t]`` from ``u[t]`` and the state, then advances the state.
    The result equals :meth:`HammersteinModel.simulate` on the same inputs to rounding.

    Parameters
    ----------
    model : HammersteinModel
    initial : ndarray of shape (nu,), optional
        Constant input whose steady state the blocks start in; zero state if omitted.
    """

    __slots__ = ("_mats", "_states", "model", "n_steps")

    def __init__(self, model: HammersteinModel, initial: NDArray[np.float64] | None = None):
        self.model = model
        self.n_steps = 0
        self._mats = [blk.state_space() for blk in model.blocks]
        if initial is None:
            self._states = [np.zeros(blk.order) for blk in model.blocks]
        else:
            u0 = model._u1(initial, "initial")
            self._states = [
                blk.steady_state_x(float(f(u0[i])))
                for i, (f, blk) in enumerate(zip(model.nonlinearities, model.blocks, strict=True))
            ]

    @property
    def states(self) -> tuple[NDArray[np.float64], ...]:
        """Copies of the block states."""
        return tuple(s.copy() for s in self._states)

    def set_states(self, states: Sequence[ArrayLike]) -> None:
        """Replace the block states (e.g. restored from storage)."""
        if len(states) != self.model.nu:
            raise InvalidInputError(
                f"states must hold one array per input ({self.model.nu}), got {len(states)}"
            )
        new = []
        for i, (s, blk) in enumerate(zip(states, self.model.blocks, strict=True)):
            arr = _as_float_array(s, f"states[{i}]")
            if arr.shape != (blk.order,):
                raise InvalidInputError(
                    f"states[{i}] must have shape ({blk.order},), got {arr.shape}"
                )
            new.append(arr.copy())
        self._states = new

    def output(self, u: ArrayLike) -> float:
        """``y`` at this sample for input ``u`` without advancing the state."""
        ua = self.model._u1(u, "u")
        y = 0.0
        for i, (f, (_, _, c, d)) in enumerate(
            zip(self.model.nonlinearities, self._mats, strict=True)
        ):
            w = float(f(ua[i]))
            y += float(c @ self._states[i]) + d * w
        return y

    def step(self, u: ArrayLike) -> float:
        """Feed one input sample ``u`` (shape ``(nu,)``); return ``y`` at this sample."""
        ua = self.model._u1(u, "u")
        y = 0.0
        for i, (f, (a, b, c, d)) in enumerate(
            zip(self.model.nonlinearities, self._mats, strict=True)
        ):
            w = float(f(ua[i]))
            x = self._states[i]
            y += float(c @ x) + d * w
            self._states[i] = a @ x + b * w
        self.n_steps += 1
        return y
