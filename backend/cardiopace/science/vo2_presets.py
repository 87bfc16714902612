"""The thesis's Δ%VO2 Hammerstein models for cycling and rowing, as data.

Inputs, in this order (:data:`VO2_INPUTS`): ER in Hz; ΔRespR = RespR - RespR_rest in
breaths/min; Δ%HRmax = (HR - HR_rest) / HR_max, a fraction. Output: Δ%VO2 =
(VO2 - VO2rest) / VO2max, a fraction, so ``VO2_est = VO2rest + VO2max * Δ%VO2``
(ml/min/kg). Sample time 10 s.

Transcription choices (each ambiguity of the source, and how it is read):

- **Input order.** The thesis says "the input vector consists of the inputs ER, RespR,
  and Δ%HRmax", and Table "Estimated coefficient f(u)" lists ER, ΔRespR, Δ%HRmax in that
  order, so B1/F1 ↔ ER, B2/F2 ↔ ΔRespR, B3/F3 ↔ Δ%HRmax. The ARX paragraph lists the
  inputs as "ER, Δ%HRmax and ΔRespR" instead. The delays do not settle it: B1, B2, B3 have
  the same delays (2, 1, 3 samples) in the ARX Table "Estimated ARX model" and in Table
  "Estimated G(z)", so both tables use one order, but either reading is consistent with
  them. The magnitudes favour the f(u)-table order: the ARX B2 coefficients (about 1.5e-3)
  are an order of magnitude smaller than B3 (2.5e-2), as they must be if input 2 is
  ΔRespR (about 10 breaths/min) and input 3 is Δ%HRmax (about 0.3). This order is used.
- **Breakpoints.** The two rows printed under "Breakpoints" are the x row, then the y row
  (MATLAB's 2-by-r ``BreakPoints = [x; y]``): the first row is increasing and in the
  input's range (breaths/min, fraction of HRmax), the second in the output's.
- **Sigmoid.** "Non Linear Subspace 1, Linear Subspace 1" are read as the scalar
  subspaces ``Q = P = 1`` of a one-input ``sigmoidnet``, so
  ``f(x) = (x - r) L + sum_k a_k / (1 + exp(-((x - r) b_k + c_k))) + d`` (MathWorks'
  formula, translation added). With this sign the first two units of both exercises
  switch at ER = 0 (``r b + c = 0`` to the printed digits): a step between rest and any
  exercise, as the identification data (rest, exercise, recovery) need.
- **Delay operator.** The tables mix ``z^-k`` and ``q^-k`` (and drop the braces of some
  exponents); both are read as the same one-sample delay.
- **Unit of ER.** Hz (the thesis: "These units were converted into Hz for system
  identification"); the sigmoid's regressor mean 0.3583 (cycling) and 0.2808 (rowing) is
  a mean ER in Hz over data that include the rest phases.
- **Rowing B1.** Printed as ``0.4753 z^-2 + q^-3 - 1.448 q^-4``: its first coefficient
  is not 1 (the cycling B's are normalised so), transcribed as printed.

What the printed numbers give (checked in ``tests/science/test_vo2_presets.py``):

- Every ``F_i`` is stable. Largest pole radius: cycling 0.743 (ER), 0.988 (ΔRespR),
  0.516 (Δ%HRmax); rowing 0.989, 0.899, 0.492. The two near-unit poles (time constants
  of about 800 s and 900 s at Ts = 10 s) make those channels slow.
- DC gains ``G_i(1)``: cycling 3.560 (ER), 0.354 (ΔRespR), 1.535 (Δ%HRmax); rowing
  6.067, 0.592, 1.315. Two come from nearly cancelling sums of rounded coefficients:
  cycling ``F2(1) = 0.0161`` and rowing ``F1(1) = 0.0045``; the printed digits fix them to
  about ±4 % and ±25 % (cycling ``F2(1)`` is 0.0161 ± 0.0006, rowing ``F1(1)`` is
  0.0045 ± 0.0011).
- Steady-state map ``sum_i G_i(1) f_i(u_i)`` at a typical ΔRespR = 8 breaths/min and
  Δ%HRmax = 0.25: cycling 0.205 at 0.36 Hz rising to 0.478 at 1.27 Hz, where the ER term
  peaks (the sigmoid units saturate and the negative linear coefficient takes over), and
  0.476 at 1.4 Hz; the thesis identified up to 72 pedals/min = 1.2 Hz, so the last
  stretch of the band is extrapolation. Rowing 0.295 at 0.27 Hz to 0.355 at 0.666 Hz:
  plausible in size, but ER itself contributes little (0.06 over the band) and
  negatively (its term is -0.128 to -0.068): the rowing estimate is carried by ΔRespR
  and Δ%HRmax.
- At rest (ER = 0, ΔRespR = 0, Δ%HRmax = 0): cycling -0.033 (VO2_est about 1.4 ml/min/kg
  below VO2rest), rowing -0.134 (about 5.7 ml/min/kg below VO2rest: a negative VO2 for
  the reference subject). Δ%VO2 is 0 at rest by its definition, and the nonlinearities'
  constant offsets are identifiable only through their sum, so a fit is free to leave
  this sum wherever the rest samples of its data put it (the rest VO2 measured by the gas
  analyser against the Harris-Benedict VO2rest). The presets are kept as printed
  (``rest_zeroed=False``); ``rest_zeroed=True`` is the smallest documented correction:
  it shifts the ER sigmoid's output offset ``d`` by ``-y_rest / G_1(1)`` so the model
  reads exactly 0 at rest inputs, and changes nothing else (every Δ%VO2 moves by
  ``-y_rest``: +0.033 cycling, +0.134 rowing).

References
----------
Thesis, chapter "Estimation and Control of Oxygen Consumption During Cycling and Rowing
Exercises", section "System Identification for Δ%VO2": Tables "Estimated ARX model"
(``table4``), "Estimated G(z)" (``table44``), "Estimated coefficient f(u)" (``tablea``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from cardiopace.science.errors import InvalidInputError
from cardiopace.science.hammerstein import (
    HammersteinModel,
    LinearBlock,
    PiecewiseLinear,
    SigmoidNet,
)
from cardiopace.science.physiology import vo2_max, vo2_rest
from cardiopace.science.presets import TS, exercise_spec

__all__ = [
    "REFERENCE_SUBJECT",
    "VO2_ARX_INIT",
    "VO2_INPUTS",
    "Vo2ArxInit",
    "rest_output",
    "steady_state_table",
    "vo2_arx_init",
    "vo2_preset",
    "vo2_preset_names",
]

VO2_INPUTS: tuple[str, str, str] = ("er_hz", "d_resp", "d_pct_hrmax")
"""The order of the models' inputs: ER (Hz), ΔRespR (breaths/min), Δ%HRmax (fraction)."""

_NAMES: tuple[str, ...] = ("cycling", "rowing")

# Table "Estimated coefficient f(u)" (tablea), column by column.
_SIGMOID: dict[str, SigmoidNet] = {
    "cycling": SigmoidNet(
        mean=0.3583,
        linear=-0.0231,
        dilation=(368.64, 368.64, 3.19, 15.21),
        translation=(132.08, 132.08, -0.17, -7.66),
        output=(0.02, 0.02, 0.12, 0.04),
        offset=-0.0573,
    ),
    "rowing": SigmoidNet(
        mean=0.2808,
        linear=0.0256,
        dilation=(372.48, 372.48, 0.22, 168.81),
        translation=(104.59, 104.59, -0.44, -94.94),
        output=(0.01, 0.01, -0.013, -0.02),
        offset=-0.0357,
    ),
}

# ΔRespR, breaths/min -> w; rows "Breakpoints": x row, then y row.
_RESP: dict[str, PiecewiseLinear] = {
    "cycling": PiecewiseLinear(x=(5.4216, 10.7831, 16.2103), y=(0.1205, 0.1292, 0.1544)),
    "rowing": PiecewiseLinear(x=(12.5411, 12.9880, 38.6236), y=(0.1925, 0.1955, 0.4031)),
}

# Δ%HRmax, fraction -> w.
_HR: dict[str, PiecewiseLinear] = {
    "cycling": PiecewiseLinear(x=(0.1133, 0.1702, 0.5731), y=(-0.0032, 0.0147, 0.0288)),
    "rowing": PiecewiseLinear(x=(0.1082, 0.3057, 0.3254), y=(0.1213, 0.2989, 0.3133)),
}

# Table "Estimated G(z)" (table44): coefficients of z^0, z^-1, ... (leading zeros = delay).
_BLOCKS: dict[str, tuple[LinearBlock, LinearBlock, LinearBlock]] = {
    "cycling": (
        # B1 = z^-2 - 0.4828 z^-3 + 0.322 z^-4
        LinearBlock(b=(0.0, 0.0, 1.0, -0.4828, 0.322), f=(1.0, -1.091, 0.545, -0.2335, 0.01524)),
        # B2 = z^-1 - 0.7866 z^-2 - 0.2077 z^-3
        LinearBlock(b=(0.0, 1.0, -0.7866, -0.2077), f=(1.0, -1.033, 0.3887, -0.3396)),
        # B3 = z^-3
        LinearBlock(b=(0.0, 0.0, 0.0, 1.0), f=(1.0, -0.3598, 0.1091, -0.09779)),
    ),
    "rowing": (
        # B1 = 0.4753 z^-2 + q^-3 - 1.448 q^-4 (first coefficient not 1, as printed)
        LinearBlock(b=(0.0, 0.0, 0.4753, 1.0, -1.448), f=(1.0, -1.823, 1.295, -0.6901, 0.2226)),
        # B2 = z^-1 - 0.0004589 z^-2 - 0.893 q^-3
        LinearBlock(b=(0.0, 1.0, -0.0004589, -0.893), f=(1.0, -0.09835, -0.7398, 0.01827)),
        # B3 = z^-3
        LinearBlock(b=(0.0, 0.0, 0.0, 1.0), f=(1.0, -0.1031, -0.08355, -0.05281)),
    ),
}


@dataclass(frozen=True, slots=True)
class Vo2ArxInit:
    """One exercise's ARX initial guess (Table "Estimated ARX model").

    ``A(z) y = B1(z) ER + B2(z) ΔRespR + B3(z) Δ%HRmax + e`` (input order as above),
    coefficients in powers of ``z^-1`` from ``z^0``.

    Attributes
    ----------
    a : tuple of float
        ``(1, a_1, a_2, a_3)``.
    b : tuple of tuple of float
        ``(B1, B2, B3)``, each with its leading zeros (the delay).
    """

    a: tuple[float, ...]
    b: tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]

    def as_blocks(self) -> tuple[LinearBlock, ...]:
        """The ARX model as three ``B_i / A`` blocks (the thesis's initial ``G(z)``)."""
        return tuple(LinearBlock(b=bi, f=self.a) for bi in self.b)


VO2_ARX_INIT: dict[str, Vo2ArxInit] = {
    "cycling": Vo2ArxInit(
        a=(1.0, -1.349, 0.7379, -0.2106),
        b=(
            (0.0, 0.0, 0.1084, -0.006307, 0.01486),
            (0.0, 0.001481, -0.001687),
            (0.0, 0.0, 0.0, 0.02519),
        ),
    ),
    "rowing": Vo2ArxInit(
        a=(1.0, -1.4, 0.6581, -0.1394),
        b=(
            (0.0, 0.0, 0.01638, 0.07326, 0.01223),
            (0.0, -0.001884, 0.001405),
            (0.0, 0.0, 0.0, -0.002912),
        ),
    ),
}
"""Thesis Table "Estimated ARX model" per exercise (a module-level constant: frozen data)."""


def _check_name(exercise: str) -> str:
    key = str(exercise).lower() if isinstance(exercise, str) else exercise
    if key not in _NAMES:
        raise InvalidInputError(
            f"exercise must be one of {', '.join(_NAMES)} (the thesis has no VO2 model for "
            f"walking), got {exercise!r}"
        )
    return str(key)


def vo2_preset_names() -> tuple[str, ...]:
    """The exercises that have a thesis VO2 model: ``("cycling", "rowing")``."""
    return _NAMES


def vo2_preset(exercise: str, *, rest_zeroed: bool = False) -> HammersteinModel:
    """The thesis's Δ%VO2 Hammerstein model of ``exercise``.

    Parameters
    ----------
    exercise : str
        'cycling' or 'rowing'.
    rest_zeroed : bool
        False (default): the tables as printed. True: the ER sigmoid's output offset is
        shifted so that the steady output at rest inputs (0, 0, 0) is exactly 0 (module
        docstring: the printed rowing model reads -0.134 at rest).

    Returns
    -------
    HammersteinModel
        Inputs :data:`VO2_INPUTS`, output Δ%VO2 (fraction), ``ts`` = 10 s.

    Raises
    ------
    InvalidInputError
        For any other exercise (walking has no VO2 model in the thesis).

    References
    ----------
    Thesis Tables "Estimated coefficient f(u)" and "Estimated G(z)".

    Examples
    --------
    >>> m = vo2_preset("cycling")
    >>> m.input_names
    ('er_hz', 'd_resp', 'd_pct_hrmax')
    """
    key = _check_name(exercise)
    model = HammersteinModel(
        nonlinearities=(_SIGMOID[key], _RESP[key], _HR[key]),
        blocks=_BLOCKS[key],
        input_names=VO2_INPUTS,
        ts=TS,
    )
    if not rest_zeroed:
        return model
    y_rest = rest_output(model)
    sig = _SIGMOID[key]
    shifted = replace(sig, offset=sig.offset - y_rest / model.blocks[0].dc_gain())
    return replace(model, nonlinearities=(shifted, *model.nonlinearities[1:]))


def rest_output(model: HammersteinModel) -> float:
    """Steady Δ%VO2 of ``model`` at rest inputs (ER = 0, ΔRespR = 0, Δ%HRmax = 0)."""
    return float(model.steady_state(np.zeros(model.nu)))


REFERENCE_SUBJECT: dict[str, float | str] = {
    "sex": "male",
    "age": 26.0,
    "mass_kg": 70.0,
    "height_cm": 170.0,
    "hr_rest": 70.0,
}
"""The subject of :func:`steady_state_table`: close to the mean of the thesis's six
(Table "Subjects: physical characteristics": 26.3 years, 69.5 kg, 169.5 cm), HR_rest
70 bpm. VO2rest 3.503 and VO2max 42.49 ml/min/kg."""


def steady_state_table(
    exercise: str,
    er_values_hz: Sequence[float] | None = None,
    d_resp: float = 8.0,
    d_pct_hrmax: float = 0.25,
    *,
    vo2_rest_ml_min_kg: float | None = None,
    vo2_max_ml_min_kg: float | None = None,
    rest_zeroed: bool = False,
) -> list[dict[str, float]]:
    """Steady-state Δ%VO2 and VO2 of the preset at a few ER values, for a reference subject.

    Parameters
    ----------
    exercise : str
        'cycling' or 'rowing'.
    er_values_hz : sequence of float, Hz, optional
        Default: five values evenly spread over the exercise's ER band.
    d_resp : float, breaths/min
        ΔRespR held fixed (default 8).
    d_pct_hrmax : float
        Δ%HRmax held fixed, a fraction (default 0.25).
    vo2_rest_ml_min_kg, vo2_max_ml_min_kg : float, ml/min/kg, optional
        Default: those of :data:`REFERENCE_SUBJECT`.
    rest_zeroed : bool
        As in :func:`vo2_preset`.

    Returns
    -------
    list of dict
        One row per ER: ``er_hz``, ``er_per_min``, ``d_resp``, ``d_pct_hrmax``,
        ``d_pct_vo2`` (fraction) and ``vo2_ml_min_kg = VO2rest + VO2max Δ%VO2``.

    References
    ----------
    Thesis, section "Estimating Rest and Maximum VO2"; Tables "Estimated G(z)" and
    "Estimated coefficient f(u)".

    Examples
    --------
    >>> rows = steady_state_table("cycling", [1.0])
    >>> round(rows[0]["d_pct_vo2"], 3), round(rows[0]["vo2_ml_min_kg"], 2)
    (0.454, 22.79)
    """
    model = vo2_preset(exercise, rest_zeroed=rest_zeroed)
    if er_values_hz is None:
        lo, hi = exercise_spec(exercise).band
        er = np.linspace(lo, hi, 5)
    else:
        er = np.asarray(er_values_hz, dtype=np.float64).reshape(-1)
        if er.size == 0 or not np.all(np.isfinite(er)) or np.any(er < 0):
            raise InvalidInputError(
                f"er_values_hz must be finite values >= 0 Hz, got {list(er_values_hz)}"
            )
    ref = REFERENCE_SUBJECT
    v_rest = (
        vo2_rest(str(ref["sex"]), float(ref["age"]), float(ref["mass_kg"]), float(ref["height_cm"]))
        if vo2_rest_ml_min_kg is None
        else float(vo2_rest_ml_min_kg)
    )
    v_max = (
        vo2_max(float(ref["age"]), float(ref["hr_rest"]))
        if vo2_max_ml_min_kg is None
        else float(vo2_max_ml_min_kg)
    )
    u = np.column_stack([er, np.full(er.size, float(d_resp)), np.full(er.size, float(d_pct_hrmax))])
    dv = np.asarray(model.steady_state(u))
    return [
        {
            "er_hz": float(e),
            "er_per_min": float(e) * 60.0,
            "d_resp": float(d_resp),
            "d_pct_hrmax": float(d_pct_hrmax),
            "d_pct_vo2": float(d),
            "vo2_ml_min_kg": v_rest + v_max * float(d),
        }
        for e, d in zip(er, dv, strict=True)
    ]


def vo2_arx_init(exercise: str) -> Vo2ArxInit:
    """The ARX initial guess of ``exercise`` (Table "Estimated ARX model")."""
    return VO2_ARX_INIT[_check_name(exercise)]
