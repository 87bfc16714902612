"""The parameter vector of a Hammerstein fit, and its start from an ARX fit.

Private to :mod:`cardiopace.science.hammerstein_fit`: :class:`Layout` maps a
:class:`~cardiopace.science.hammerstein.HammersteinModel` to the vector the solver moves
(the first free coefficient of every ``B_i`` fixed to 1, the pwlinear breakpoints as
log-increments so that they stay ordered) and back; :func:`initial_model` is the start
when the caller gives none.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from cardiopace.science.errors import IdentificationError
from cardiopace.science.hammerstein import (
    HammersteinModel,
    LinearBlock,
    Nonlinearity,
    PiecewiseLinear,
    SigmoidNet,
)

if TYPE_CHECKING:
    from cardiopace.science.hammerstein_fit import HammersteinStructure

__all__ = ["Experiment", "Layout", "initial_model"]

Experiment = tuple[NDArray[np.float64], NDArray[np.float64]]
"""One experiment ``(u, y)``: inputs of shape ``(N, nu)`` and output of shape ``(N,)``."""


# ---- parameter vector <-> model --------------------------------------------------------


def _nl_size(kind: str, r: int) -> int:
    return 2 + 3 * r if kind == "sigmoid" else 2 * r


def _pack_nl(f: Nonlinearity) -> list[float]:
    if isinstance(f, SigmoidNet):
        return [f.linear, f.offset, *f.dilation, *f.translation, *f.output]
    dx = np.diff(np.asarray(f.x))
    return [f.x[0], *np.log(dx).tolist(), *f.y]


def _unpack_nl(kind: str, r: int, p: NDArray[np.float64], mean: float) -> Nonlinearity:
    if kind == "sigmoid":
        return SigmoidNet(
            mean,
            float(p[0]),
            tuple(p[2 : 2 + r].tolist()),
            tuple(p[2 + r : 2 + 2 * r].tolist()),
            tuple(p[2 + 2 * r : 2 + 3 * r].tolist()),
            float(p[1]),
        )
    x = float(p[0]) + np.concatenate([[0.0], np.cumsum(np.exp(np.clip(p[1:r], -50, 50)))])
    return PiecewiseLinear(tuple(x.tolist()), tuple(p[r : 2 * r].tolist()))


def _scale_nl(f: Nonlinearity, g: float) -> Nonlinearity:
    """``g * f``."""
    if isinstance(f, SigmoidNet):
        return SigmoidNet(
            f.mean,
            f.linear * g,
            f.dilation,
            f.translation,
            tuple(a * g for a in f.output),
            f.offset * g,
        )
    return PiecewiseLinear(f.x, tuple(v * g for v in f.y))


def _normalise(f: Nonlinearity, blk: LinearBlock, nk: int) -> tuple[Nonlinearity, LinearBlock]:
    """Move the gain of ``B`` into ``f`` so that ``b[nk] == 1``."""
    g = blk.b[nk] if nk < len(blk.b) else 0.0
    if g == 0.0 or not math.isfinite(g):
        return f, blk
    return _scale_nl(f, g), LinearBlock(tuple(v / g for v in blk.b), blk.f)


class Layout:
    """Where each input's parameters sit in the vector."""

    def __init__(self, s: HammersteinStructure, means: NDArray[np.float64]):
        self.s = s
        self.means = means
        self.slices: list[tuple[slice, slice, slice]] = []
        k = 0
        for i in range(s.nu):
            m = _nl_size(s.kinds[i], s.units[i])
            nl = slice(k, k + m)
            k += m
            bs = slice(k, k + s.nb[i] - 1)
            k += s.nb[i] - 1
            fs = slice(k, k + s.nf[i])
            k += s.nf[i]
            self.slices.append((nl, bs, fs))
        self.size = k

    def pack(self, model: HammersteinModel) -> NDArray[np.float64]:
        p = np.zeros(self.size)
        for i, (nl, bs, fs) in enumerate(self.slices):
            f, blk = _normalise(model.nonlinearities[i], model.blocks[i], self.s.nk[i])
            p[nl] = _pack_nl(f)
            b = np.zeros(self.s.nk[i] + self.s.nb[i])
            b[: min(b.size, len(blk.b))] = blk.b[: b.size]
            p[bs] = b[self.s.nk[i] + 1 :]
            ff = np.zeros(self.s.nf[i] + 1)
            ff[: min(ff.size, len(blk.f))] = blk.f[: ff.size]
            p[fs] = ff[1:]
        return p

    def nls(self, p: NDArray[np.float64]) -> list[Nonlinearity]:
        return [
            _unpack_nl(self.s.kinds[i], self.s.units[i], p[nl], float(self.means[i]))
            for i, (nl, _, _) in enumerate(self.slices)
        ]

    def polys(
        self, p: NDArray[np.float64]
    ) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
        out = []
        for i, (_, bs, fs) in enumerate(self.slices):
            b = np.concatenate([np.zeros(self.s.nk[i]), [1.0], p[bs]])
            f = np.concatenate([[1.0], p[fs]])
            out.append((b, f))
        return out

    def model(self, p: NDArray[np.float64], names: tuple[str, ...], ts: float) -> HammersteinModel:
        blocks = tuple(LinearBlock(tuple(b.tolist()), tuple(f.tolist())) for b, f in self.polys(p))
        return HammersteinModel(tuple(self.nls(p)), blocks, names, ts)


# ---- initial model ---------------------------------------------------------------------


def _stabilise(f: NDArray[np.float64]) -> NDArray[np.float64]:
    """Reflect roots outside the unit circle to ``1/conj(z)`` (shrunk a little)."""
    if f.size <= 1:
        return f
    r = np.roots(f)
    big = np.abs(r) >= 0.99
    if not np.any(big):
        return f
    r[big] = 0.98 / np.conj(r[big])
    return np.real(np.poly(r)).astype(np.float64)


def _arx_init(
    exps: list[Experiment], s: HammersteinStructure, na: int
) -> tuple[NDArray[np.float64], list[NDArray[np.float64]]]:
    """Least squares ``A(q) y = sum_i B_i(q) u_i`` on the raw inputs, rows per experiment.

    (:func:`cardiopace.science.arx.fit_arx` takes one input only, hence this small fit.)
    """
    start = max([na, *[s.nk[i] + s.nb[i] - 1 for i in range(s.nu)]])
    rows, targets = [], []
    for u, y in exps:
        t = np.arange(start, y.size)
        if t.size == 0:
            continue
        cols = [-y[t - k] for k in range(1, na + 1)]
        for i in range(s.nu):
            cols += [u[t - s.nk[i] - j, i] for j in range(s.nb[i])]
        rows.append(np.column_stack(cols))
        targets.append(y[start:])
    if not rows:
        raise IdentificationError("the experiments are too short for the requested orders")
    phi = np.vstack(rows)
    theta = np.linalg.lstsq(phi, np.concatenate(targets), rcond=None)[0]
    a = _stabilise(np.concatenate([[1.0], theta[:na]]))
    bs: list[NDArray[np.float64]] = []
    k = na
    for i in range(s.nu):
        bs.append(np.asarray(theta[k : k + s.nb[i]], dtype=np.float64))
        k += s.nb[i]
    return a, bs


def initial_model(
    exps: list[Experiment],
    s: HammersteinStructure,
    means: NDArray[np.float64],
    names: tuple[str, ...],
    ts: float,
) -> HammersteinModel:
    """The fit's start without an initial model (the module's notes)."""
    u_all = np.vstack([u for u, _ in exps])
    nls: list[Nonlinearity] = []
    for i in range(s.nu):
        lo, hi = float(np.min(u_all[:, i])), float(np.max(u_all[:, i]))
        span = hi - lo if hi > lo else 1.0
        r = s.units[i]
        if s.kinds[i] == "pwlinear":
            q = np.quantile(u_all[:, i], np.linspace(0.05, 0.95, r))
            q = np.maximum.accumulate(q + np.arange(r) * 1e-6 * span)  # strictly increasing
            nls.append(PiecewiseLinear(tuple(q.tolist()), tuple(q.tolist())))
        else:
            centres = lo + (np.arange(r) + 0.5) / r * span
            dil = np.full(r, 4.0 * r / span)
            nls.append(
                SigmoidNet(
                    float(means[i]),
                    1.0,
                    tuple(dil.tolist()),
                    tuple((-(centres - means[i]) * dil).tolist()),
                    tuple(np.full(r, 0.05 * span).tolist()),
                    float(means[i]),
                )
            )
    blocks: list[LinearBlock] = []
    cache: dict[int, tuple[NDArray[np.float64], list[NDArray[np.float64]]]] = {}
    for i in range(s.nu):
        na = s.nf[i]
        if na not in cache:
            cache[na] = _arx_init(exps, s, na)
        a, bs = cache[na]
        b = np.concatenate([np.zeros(s.nk[i]), bs[i]])
        if b[s.nk[i]] == 0.0 or not np.any(b):
            b[s.nk[i]] = 1e-6
        blocks.append(LinearBlock(tuple(b.tolist()), tuple(a.tolist())))
    return HammersteinModel(tuple(nls), tuple(blocks), names, ts)
