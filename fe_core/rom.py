"""Reduced-order models of the finger by relaxed vector fitting of sampled frequency responses.

pyMOR-style reductor: ``VectorFittingReductor(sampler, ...).reduce()`` returns a
:class:`ReducedModel` (continuous-time, strictly proper, stable LTI system) that the FMU steps.

What is fitted
--------------
The sampler returns the transfer matrix the FMU exposes, *per unit handle acceleration*:

- motion outputs (segment accelerations): the transmissibility ``T(iω) = H_u(iω)``, the
  displacement response per unit handle displacement (the factors −ω² of both accelerations
  cancel). ``T(0)`` is a static solve and is free, exact data (``T(0) = I`` for a finger that
  follows the handle rigidly at DC);
- force outputs (dynamic contact force, MCP force): ``G(iω) = H_F(iω) / (−ω²)``, the force per
  handle displacement divided by −ω². Fitting this quantity directly keeps the model strictly
  proper (``H_F ~ k + iωc`` at high frequency so ``G ~ c/(iω)``). Its DC value is the limit
  ``lim H_F/s²``, which is finite exactly when damping acts on *relative* deformation; it is the
  static force per unit quasi-static acceleration (a static solve with the inertial load), not
  something a displacement solve at ω = 0 can give (0/0). If damping acts on absolute velocity
  (αM, βK on contact springs) then ``G ~ c/s`` at DC, a pole at s = 0 that no stable ROM can
  represent; see :func:`per_acceleration_sampler` for how the DC entries are supplied.

Model (common poles for all p·m curves, no feedthrough)::

    H(s) ≈ Σ_j R_j / (s − a_j),     R_j ∈ C^{p×m},  Re a_j < 0,  D = 0

Poles by relaxed vector fitting (Gustavsen 2006): with a weight w_i = 1/peak_i per curve,
solve in the least-squares sense, for all curves i at once,

    w_i [Σ_j c_ij φ_j(s_k) − H_i(s_k) (Σ_j c̃_j φ_j(s_k) + d̃)] = 0,
    Re Σ_k (Σ_j c̃_j φ_j(s_k) + d̃) = K        (relaxation / non-triviality row)

(φ_j = 1/(s − a_j) in a real basis for complex pairs) and move the poles to the zeros of
σ(s) = Σ c̃_j φ_j + d̃: eig(Λ − b c̃ᵀ/d̃). Unstable poles are reflected into the left half
plane and, optionally, the damping ratio of complex poles is floored. Residues then follow by
linear least squares with the exact DC equality ``H(0) = −Σ R_j/a_j = H_static``.

Adaptive sampling and error estimate
------------------------------------
Samples are evenly spaced in log f over the fitting range (10–5000 Hz) plus a few below 10 Hz
and the static solve. Fits of order n and n − 6 from the same samples are compared on a dense
grid: their difference, as % of each curve's peak (or of its output's peak over a vector
input, ``input_groups``), is the error estimate (conservative: it is
roughly the error of the n − 6 fit). A new solve goes where they disagree most (relative to the
band's target) until the targets are met or the solve budget is spent. 2–3 solves are held back
and never fitted: they check the estimate. The stated error per band is the larger of both.
"""
from __future__ import annotations

import logging

import ctypes
import json
import os
import time
import warnings
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import scipy.linalg as sla

Sampler = Callable[[float], np.ndarray]  # f (Hz) -> complex (p, m); f = 0 is the static solve

FORMAT = "fingervib-rom"
FORMAT_VERSION = 1

#: (name, f_lo Hz, f_hi Hz, target % of peak or None = report only). The two targeted bands are
#: the issue's acceptance figures.
DEFAULT_BANDS: tuple[tuple[str, float, float, float | None], ...] = (
    ("below_10Hz", 0.0, 10.0, None),
    ("10_1000Hz", 10.0, 1000.0, 1.0),
    ("1_5kHz", 1000.0, 5000.0, 3.0),
)

log = logging.getLogger(__name__)


class UnstableModelError(RuntimeError):
    """A reduced model has a pole with Re ≥ 0."""


class ROMFileError(ValueError):
    """A ROM file is missing, corrupt or not a fingervib ROM."""


# ----------------------------------------------------------------------------------------------
# BLAS threads
# ----------------------------------------------------------------------------------------------

@lru_cache(maxsize=1)
def _openblas_thread_controls() -> tuple:
    """(get, set) function pairs of every OpenBLAS loaded in this process (numpy and scipy
    bundle their own). Found through /proc/self/maps; empty where that does not exist."""
    pairs = []
    try:
        with open("/proc/self/maps") as fh:
            paths = {ln.split()[-1] for ln in fh if "openblas" in ln.lower() and ".so" in ln}
    except OSError:
        return ()
    names = (("openblas_get_num_threads", "openblas_set_num_threads"),
             ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
             ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"))
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for g, s in names:
            if hasattr(lib, g) and hasattr(lib, s):
                getf, setf = getattr(lib, g), getattr(lib, s)
                getf.restype, setf.argtypes = ctypes.c_int, [ctypes.c_int]
                pairs.append((getf, setf))
                break
    return tuple(pairs)


@contextmanager
def blas_threads(n: int = 1):
    """Limit OpenBLAS to ``n`` threads inside the block. The fit is thousands of small QRs and
    least-squares solves: with two OpenBLAS threads on this 2-core machine (busy with FE
    solves) they ran 15–50× slower than single-threaded (measured: a 1210×31 lstsq 76 ms vs
    1.6 ms). Uses threadpoolctl when installed; otherwise OpenBLAS's own setter via ctypes;
    a no-op where neither works."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        threadpool_limits = None
    if threadpool_limits is not None:
        with threadpool_limits(n, user_api="blas"):
            yield
        return
    controls = _openblas_thread_controls()
    old = [g() for g, _ in controls]
    for _, s in controls:
        s(n)
    try:
        yield
    finally:
        for (_, s), k in zip(controls, old):
            s(k)


# ----------------------------------------------------------------------------------------------
# Pole sets and the real partial-fraction basis
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class PoleSet:
    """Poles of a real rational function: ``real`` (nr,) and ``upper`` (nc,) with Im > 0; the
    conjugates of ``upper`` are implied. Order n = nr + 2 nc."""
    real: np.ndarray
    upper: np.ndarray

    @property
    def order(self) -> int:
        return self.real.size + 2 * self.upper.size

    def all(self) -> np.ndarray:
        """All n poles: reals, then each upper pole followed by its conjugate."""
        pairs = np.column_stack([self.upper, self.upper.conj()]).reshape(-1)
        return np.concatenate([self.real.astype(complex), pairs])


def split_poles(lam: np.ndarray, rtol: float = 1e-9) -> PoleSet:
    """Sort eigenvalues of a real matrix into real poles and upper-half-plane poles."""
    lam = np.asarray(lam, dtype=complex)
    is_real = np.abs(lam.imag) <= rtol * np.maximum(np.abs(lam), 1e-300)
    return PoleSet(np.sort(lam[is_real].real), np.sort_complex(lam[~is_real & (lam.imag > 0)]))


def basis(s: np.ndarray, poles: PoleSet) -> np.ndarray:
    """Real-coefficient partial-fraction basis Φ (K, n), complex valued.

    Real pole a: φ = 1/(s − a). Pair (a, ā): φ₁ = 1/(s−a) + 1/(s−ā), φ₂ = i/(s−a) − i/(s−ā),
    so that real coefficients (c₁, c₂) stand for the residue r = c₁ + i c₂ at a (and r̄ at ā).
    """
    s = np.asarray(s, dtype=complex)[:, None]
    cols = [1.0 / (s - poles.real[None, :])]
    if poles.upper.size:
        p1 = 1.0 / (s - poles.upper[None, :])
        p2 = 1.0 / (s - poles.upper.conj()[None, :])
        pair = np.stack([p1 + p2, 1j * p1 - 1j * p2], axis=-1).reshape(s.shape[0], -1)
        cols.append(pair)
    return np.concatenate(cols, axis=1)


def state_form(poles: PoleSet) -> tuple[np.ndarray, np.ndarray]:
    """(Λ, b) real with Φ(s)ᵀ c = cᵀ (sI − Λ)⁻¹ b for the basis of :func:`basis`.

    Real pole: Λ = a, b = 1. Pair: Λ = [[a', a''], [−a'', a']], b = [2, 0].
    """
    n = poles.order
    lam, b = np.zeros((n, n)), np.zeros(n)
    nr = poles.real.size
    lam[np.arange(nr), np.arange(nr)] = poles.real
    b[:nr] = 1.0
    for q, a in enumerate(poles.upper):
        i = nr + 2 * q
        lam[i:i + 2, i:i + 2] = [[a.real, a.imag], [-a.imag, a.real]]
        b[i] = 2.0
    return lam, b


def realify(A: np.ndarray) -> np.ndarray:
    """Stack real and imaginary parts of complex rows: one complex equation = two real ones."""
    return np.concatenate([A.real, A.imag], axis=0)


def initial_poles(order: int, f_lo_hz: float, f_hi_hz: float, zeta: float = 0.05) -> PoleSet:
    """Starting poles: complex pairs with log-spaced natural frequencies over [f_lo, f_hi] and
    a small damping ratio (Gustavsen's recipe); one real pole at f_lo if the order is odd."""
    nc = order // 2
    wn = 2 * np.pi * np.geomspace(f_lo_hz, f_hi_hz, max(nc, 1))[:nc]
    upper = wn * (-zeta + 1j * np.sqrt(1 - zeta**2))
    real = -2 * np.pi * np.array([f_lo_hz] * (order % 2))
    return PoleSet(real, upper)


def enforce_stability(poles: PoleSet, zeta_min: float | None = None, tiny: float = 1e-9) -> PoleSet:
    """Reflect right-half-plane poles (a → −ā keeps |a|, the resonance frequency) and raise the
    damping ratio of complex poles to ``zeta_min``: spurious sharp poles between samples are
    what makes a fit of dense, damped modes ring (measured: floor ~0.7·√(αβ) suppresses them)."""
    real = -np.abs(poles.real)
    real = np.where(real == 0.0, -tiny, real)
    up = poles.upper.copy()
    up = -np.abs(up.real) + 1j * up.imag
    mag = np.abs(up)
    up = np.where(up.real == 0.0, -tiny * mag + 1j * up.imag, up)
    if zeta_min is not None and zeta_min > 0:
        zeta = -up.real / mag
        low = zeta < zeta_min
        up[low] = mag[low] * (-zeta_min + 1j * np.sqrt(1 - zeta_min**2))
    return PoleSet(real, up)


# ----------------------------------------------------------------------------------------------
# Vector fitting
# ----------------------------------------------------------------------------------------------

def relocate_poles(s: np.ndarray, Hw: np.ndarray, poles: PoleSet) -> PoleSet:
    """One relaxed pole-relocation step for all curves (columns of ``Hw``) at once.

    ``Hw`` (K, N) holds the weighted data w_i H_i(s_k); NaN entries (e.g. an unknown DC value)
    drop that equation. Each curve's rows [Φ, −H_i Φ, −H_i] are QR-reduced, and only the block
    of the shared unknowns (c̃, d̃) is kept (the "fast VF" elimination of the c_i).
    """
    Phi = basis(s, poles)
    n = Phi.shape[1]
    K = s.size
    scale = 1.0 / np.maximum(np.linalg.norm(realify(Phi), axis=0), 1e-300)  # column scaling
    Phis = Phi * scale
    blocks = []
    for Hi in Hw.T:
        ok = np.isfinite(Hi)
        if not np.any(ok):
            continue
        h = Hi[ok][:, None]
        Ai = realify(np.concatenate([Phis[ok], -h * Phis[ok], -h / np.sqrt(K)], axis=1))
        R = np.linalg.qr(Ai, mode="r")
        blocks.append(R[n:2 * n + 1, n:])
    # relaxation: Re Σ_k σ(s_k) = K, weighted like the data so it neither dominates nor vanishes
    weight = np.sqrt(np.nansum(np.abs(Hw) ** 2)) / K
    relax = np.concatenate([np.sum(Phis.real, axis=0), [K / np.sqrt(K)]]) * weight
    Amat = np.vstack(blocks + [relax[None, :]])
    rhs = np.zeros(Amat.shape[0])
    rhs[-1] = weight * K
    x = np.linalg.lstsq(Amat, rhs, rcond=None)[0]
    c_t = x[:n] * scale
    d_t = x[n] / np.sqrt(K)
    if abs(d_t) < 1e-8:  # σ's constant must not vanish (zeros of σ → ∞); Gustavsen's guard
        d_t = 1e-8 if d_t >= 0 else -1e-8
    lam, b = state_form(poles)
    return split_poles(np.linalg.eigvals(lam - np.outer(b, c_t) / d_t))


def identify_residues(s: np.ndarray, H: np.ndarray, poles: PoleSet,
                      dc: np.ndarray | None) -> np.ndarray:
    """Real basis coefficients X (n, N) minimising Σ_k |Φ(s_k) x_i − H_i(s_k)|² per curve,
    subject, for curves with a finite ``dc[i]``, to the exact DC row Φ(0) x_i = dc[i]
    (null-space method; Φ(0) is real). Rows with s = 0 are not used as data (the constraint
    replaces them) and NaN data entries are skipped curve by curve."""
    Phi = basis(s, poles)
    n = Phi.shape[1]
    scale = 1.0 / np.maximum(np.linalg.norm(realify(Phi), axis=0), 1e-300)
    A = realify(Phi * scale)
    Hr = realify(H)
    N = H.shape[1]
    X = np.zeros((n, N))
    has_dc = np.zeros(N, bool) if dc is None else np.isfinite(dc)
    g = basis(np.zeros(1), poles)[0].real * scale  # Φ(0) in scaled coordinates
    gn = g / np.dot(g, g)
    Z = sla.null_space(g[None, :])
    for constrained in (True, False):
        cols = np.flatnonzero(has_dc == constrained)
        if cols.size == 0:
            continue
        ok_rows = np.all(np.isfinite(Hr[:, cols]), axis=1)
        if not np.all(ok_rows):  # curves with missing samples: solve one by one
            groups = [[c] for c in cols]
        else:
            groups = [cols]
        for grp in groups:
            rows = np.all(np.isfinite(Hr[:, grp]), axis=1)
            Ak, Bk = A[rows], Hr[rows][:, grp]
            if constrained:
                X0 = np.outer(gn, dc[grp].real)
                Y = np.linalg.lstsq(Ak @ Z, Bk - Ak @ X0, rcond=None)[0]
                X[:, grp] = X0 + Z @ Y
            else:
                X[:, grp] = np.linalg.lstsq(Ak, Bk, rcond=None)[0]
    return X * scale[:, None]


def coefficients_to_residues(X: np.ndarray, poles: PoleSet) -> np.ndarray:
    """Complex residues (n_all, N) aligned with ``poles.all()`` from real coefficients."""
    nr = poles.real.size
    c1, c2 = X[nr::2], X[nr + 1::2]
    r = c1 + 1j * c2
    pairs = np.stack([r, r.conj()], axis=1).reshape(-1, X.shape[1])
    return np.concatenate([X[:nr].astype(complex), pairs], axis=0)


@dataclass(frozen=True, eq=False)
class RationalFit:
    """H(s) = Σ_j R_j/(s − a_j): ``poles`` (n,) complex incl. conjugates, ``residues``
    (n, p, m). Strictly proper, real (conjugate poles carry conjugate residues)."""
    poles: np.ndarray
    residues: np.ndarray
    rms: float = np.nan  # weighted rms misfit on the fitted samples (fraction of peak)

    @property
    def order(self) -> int:
        return self.poles.size

    def __call__(self, f_hz) -> np.ndarray:
        s = 2j * np.pi * np.atleast_1d(np.asarray(f_hz, dtype=float))
        return np.einsum("kn,npm->kpm", 1.0 / (s[:, None] - self.poles[None, :]), self.residues)


def curve_peaks(H: np.ndarray, input_groups: Sequence[Sequence[int]] | None = None) -> np.ndarray:
    """Peak |H| over frequency of each curve (p, m); 1 where a curve is identically zero so
    that normalised errors stay finite.

    ``input_groups``: sets of input columns that are the components of one vector input (the
    handle's acceleration in x, y, z). The curves of an output and a group share one peak, that
    of the output's response to the vector, max_f ‖H[f, o, group]‖₂: an error is then measured
    against what the output does for an input of unit size in any direction, whatever frame
    the components are written in. Per curve, a cross term that is near zero in the model's
    frame (the normal grip force per handle motion along the handle's axis, ~0.05 % of its
    response across the axis) would otherwise turn an absolute error far below anything
    physical into several % of "its" peak. Columns in no group keep their own peak.
    """
    A = np.abs(H)
    pk = np.nanmax(A, axis=0)
    for grp in input_groups or ():
        cols = list(grp)
        pk[:, cols] = np.nanmax(np.sqrt(np.sum(A[..., cols] ** 2, axis=-1)), axis=0)[:, None]
    return np.where(pk > 0, pk, 1.0)


def _vector_fit(f_hz: np.ndarray, H: np.ndarray, order: int, *, dc: np.ndarray | None = None,
                n_iter: int = 20, zeta_min: float | None = None,
                init: PoleSet | None = None, peaks: np.ndarray | None = None) -> RationalFit:
    """Body of :func:`vector_fit`: pole relocation iterations, then residues with exact DC."""
    f_hz = np.asarray(f_hz, dtype=float)
    K, p, m = H.shape
    at0 = f_hz == 0.0
    if dc is None and np.any(at0):
        dc = H[np.argmax(at0)]
    dcv = None if dc is None else np.asarray(dc, dtype=complex).reshape(p * m)
    if dcv is not None:
        fin = dcv[np.isfinite(dcv)]
        if fin.size and np.any(np.abs(fin.imag) > 1e-12 * max(np.abs(fin).max(), 1e-300)):
            raise ValueError("DC values of a real system must be real")
    peaks = curve_peaks(H) if peaks is None else peaks
    w = (1.0 / peaks).reshape(p * m)
    s = 2j * np.pi * f_hz
    Hf = H.reshape(K, p * m)
    data = ~at0 if dcv is not None else np.ones(K, bool)
    fpos = f_hz[f_hz > 0]
    poles = init if init is not None else initial_poles(order, fpos.min(), fpos.max())
    Hw = Hf * w
    best, best_rms = None, np.inf
    for _ in range(max(n_iter, 1)):
        poles = enforce_stability(relocate_poles(s, Hw, poles), zeta_min)
        X = identify_residues(s[data], Hf[data], poles, dcv)
        Rr = coefficients_to_residues(X, poles)
        allp = poles.all()
        fit = np.einsum("kn,nj->kj", 1.0 / (s[data][:, None] - allp[None, :]), Rr)
        rms = float(np.sqrt(np.nanmean(np.abs((fit - Hf[data]) * w) ** 2)))
        if rms < best_rms:
            best_rms, best = rms, (allp, Rr)
    allp, Rr = best
    return RationalFit(allp, Rr.reshape(-1, p, m), best_rms)


def vector_fit(f_hz, H, order: int, **kw) -> RationalFit:
    """Fit ``order`` common stable poles and residues to samples H (K, p, m) at ``f_hz`` (K,).

    Keywords: ``dc`` (p, m) exact DC values (finite entries imposed; default: the sample at
    f = 0 if there is one), ``n_iter`` relocation iterations, ``zeta_min`` damping floor,
    ``init`` starting poles, ``peaks`` per-curve peaks for the 1/peak weights. Weights 1/peak
    make every curve's misfit count in % of its own peak (the acceptance measure). The
    iteration with the smallest weighted rms misfit is returned (relocation need not converge
    monotonically on data that is not exactly rational).
    """
    with blas_threads(1):
        return _vector_fit(np.asarray(f_hz, dtype=float), np.asarray(H, dtype=complex), order, **kw)


# ----------------------------------------------------------------------------------------------
# Error measures
# ----------------------------------------------------------------------------------------------

def band_errors_pct(f_hz: np.ndarray, H_a: np.ndarray, H_b: np.ndarray, peaks: np.ndarray,
                    bands) -> np.ndarray:
    """max_{f in band} |H_a − H_b| / peak × 100 per band and curve → (n_bands, p, m).
    NaN where a band holds no frequency. Bands are half-open [lo, hi) except the last edge."""
    err = np.abs(H_a - H_b) / peaks * 100.0
    out = np.full((len(bands),) + peaks.shape, np.nan)
    for b, (_, lo, hi, _t) in enumerate(bands):
        inb = (f_hz >= lo) & (f_hz <= hi)
        if np.any(inb):
            out[b] = np.nanmax(err[inb], axis=0)
    return out


# ----------------------------------------------------------------------------------------------
# Real state-space realisation
# ----------------------------------------------------------------------------------------------

def realise(fit: RationalFit) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Real (A, B, C, D = 0) with C (sI − A)⁻¹ B = Σ R_j/(s − a_j).

    One state per input and real pole (A = a I_m, B = I_m, C = R); two per input and complex
    pair with A = [[a', a''], [−a'', a']], B = [2, 0]ᵀ, C = [Re r, Im r] (as in
    :func:`state_form`). A is block diagonal with normal 2×2 blocks, so its eigen-decomposition
    is perfectly conditioned (fast, exact frequency response).
    """
    poles, R = fit.poles, fit.residues
    n_all, p, m = R.shape
    ps = split_poles(poles)
    blocks_A, blocks_B, blocks_C = [], [], []
    for a in ps.real:
        j = np.argmin(np.abs(poles - a))
        blocks_A.append(a * np.eye(m))
        blocks_B.append(np.eye(m))
        blocks_C.append(R[j].real)
    for a in ps.upper:
        j = np.argmin(np.abs(poles - a))
        r = R[j]
        blk = np.array([[a.real, a.imag], [-a.imag, a.real]])
        blocks_A.append(np.kron(np.eye(m), blk))
        blocks_B.append(np.kron(np.eye(m), np.array([[2.0], [0.0]])))
        Cq = np.empty((p, 2 * m))
        Cq[:, 0::2], Cq[:, 1::2] = r.real, r.imag
        blocks_C.append(Cq)
    A = sla.block_diag(*blocks_A)
    B = np.vstack(blocks_B)
    C = np.hstack(blocks_C)
    return A, B, C, np.zeros((p, m))


# ----------------------------------------------------------------------------------------------
# The reduced model
# ----------------------------------------------------------------------------------------------

def _bands_tuple(names, limits, targets):
    return tuple((str(n), float(l[0]), float(l[1]), None if not np.isfinite(t) else float(t))
                 for n, l, t in zip(names, limits, targets))


@dataclass(frozen=True, eq=False)
class ReducedModel:
    """Continuous-time, strictly proper, stable ROM  x' = A x + B u, y = C x (+ D u, D = 0).

    Inputs are handle accelerations, outputs segment accelerations and forces (SI). Error
    figures are % of each curve's peak (``meta['input_groups']``: of the output's peak over
    a vector input, :func:`curve_peaks`) per band (``band_names``/``band_limits_hz``):
    ``error_estimate_pct`` from the n vs n − 6 comparison on a dense grid,
    ``holdout_error_pct`` from solves never used in the fit (NaN: no hold-out in that band),
    both maxima over curves; ``curve_error_pct`` (bands, p, m) is the larger of both per curve.
    """
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    poles: np.ndarray
    sample_freqs_hz: np.ndarray
    holdout_freqs_hz: np.ndarray = field(default_factory=lambda: np.zeros(0))
    band_names: tuple[str, ...] = ()
    band_limits_hz: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    band_targets_pct: np.ndarray = field(default_factory=lambda: np.zeros(0))
    error_estimate_pct: np.ndarray = field(default_factory=lambda: np.zeros(0))
    holdout_error_pct: np.ndarray = field(default_factory=lambda: np.zeros(0))
    curve_error_pct: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0)))
    converged: bool = False
    n_solves: int = 0
    name: str = "finger_rom"
    grip_force_N: float | None = None
    meta: Mapping = field(default_factory=dict)

    def __post_init__(self):
        n = self.A.shape[0]
        m, p = len(self.input_names), len(self.output_names)
        shapes = {"A": (n, n), "B": (n, m), "C": (p, n), "D": (p, m)}
        for key, shp in shapes.items():
            arr = getattr(self, key)
            if arr.shape != shp:
                raise ValueError(f"{key} has shape {arr.shape}, expected {shp}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{key} has non-finite entries")
        eig = np.linalg.eigvals(self.A) if n else np.zeros(0)
        if n and np.max(eig.real) >= 0:
            raise UnstableModelError(
                f"ROM {self.name!r} is not asymptotically stable: max Re(eig A) = {np.max(eig.real):.3g}")

    # -- derived --------------------------------------------------------------------------------
    @property
    def n_states(self) -> int:
        return self.A.shape[0]

    @property
    def order(self) -> int:
        """Number of fitted common poles (each conjugate pair counts two)."""
        return self.poles.size

    @property
    def bands(self):
        return _bands_tuple(self.band_names, self.band_limits_hz, self.band_targets_pct)

    @property
    def error_pct(self) -> dict[str, float]:
        """Stated error per band: max of estimate and hold-out check (% of peak)."""
        both = np.fmax(self.error_estimate_pct, self.holdout_error_pct)
        return {n: float(e) for n, e in zip(self.band_names, both)}

    @cached_property
    def _modal(self):
        # A is block diagonal with normal 2×2 blocks (see realise), so V is well conditioned
        lam, V = np.linalg.eig(self.A)
        return lam, self.C @ V, np.linalg.solve(V, self.B)

    def frequency_response(self, f_hz) -> np.ndarray:
        """H(i 2π f) (K, p, m) from the eigen (diagonal) form C V diag(1/(s − λ)) V⁻¹ B:
        O(K n p m), no linear solve per frequency."""
        lam, CV, VB = self._modal
        s = 2j * np.pi * np.atleast_1d(np.asarray(f_hz, dtype=float))
        H = np.einsum("pn,kn,nm->kpm", CV, 1.0 / (s[:, None] - lam[None, :]), VB)
        return H + self.D[None].astype(complex)

    def dc_gain(self) -> np.ndarray:
        """H(0) = −C A⁻¹ B + D."""
        return -self.C @ np.linalg.solve(self.A, self.B) + self.D

    def to_statespace(self):
        """python-control ``StateSpace`` with named signals (connect by name in interconnect)."""
        import control as ct
        return ct.ss(self.A, self.B, self.C, self.D, inputs=list(self.input_names),
                     outputs=list(self.output_names), name=self.name)

    # -- persistence ------------------------------------------------------------------------------
    def save(self, path) -> Path:
        """Write ``.npz`` (no pickles) atomically: a temporary file in the same folder, then
        ``os.replace``, so readers never see a half-written ROM."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta_json = json.dumps(dict(self.meta), sort_keys=True)  # fails early if not JSON-able
        arrays = dict(
            format=np.array(FORMAT), format_version=np.array(FORMAT_VERSION),
            A=self.A, B=self.B, C=self.C, D=self.D,
            input_names=np.array(self.input_names, dtype=str),
            output_names=np.array(self.output_names, dtype=str),
            poles=np.asarray(self.poles, dtype=complex),
            sample_freqs_hz=np.asarray(self.sample_freqs_hz, float),
            holdout_freqs_hz=np.asarray(self.holdout_freqs_hz, float),
            band_names=np.array(self.band_names, dtype=str),
            band_limits_hz=np.asarray(self.band_limits_hz, float).reshape(-1, 2),
            band_targets_pct=np.asarray(self.band_targets_pct, float),
            error_estimate_pct=np.asarray(self.error_estimate_pct, float),
            holdout_error_pct=np.asarray(self.holdout_error_pct, float),
            curve_error_pct=np.asarray(self.curve_error_pct, float),
            converged=np.array(bool(self.converged)), n_solves=np.array(int(self.n_solves)),
            name=np.array(self.name),
            grip_force_N=np.array(np.nan if self.grip_force_N is None else float(self.grip_force_N)),
            metadata_json=np.array(meta_json),
        )
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()
        return path

    @classmethod
    def load(cls, path) -> "ReducedModel":
        """Read a file written by :meth:`save`; any defect raises :class:`ROMFileError` naming
        the file."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                d = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
            raise ROMFileError(f"cannot read ROM file {path}: {exc}") from exc
        if str(d.get("format", "")) != FORMAT:
            raise ROMFileError(f"{path} is not a {FORMAT!r} file (format key: {d.get('format')!r})")
        if int(d["format_version"]) != FORMAT_VERSION:
            raise ROMFileError(f"{path}: format_version {int(d['format_version'])} unsupported")
        try:
            grip = float(d["grip_force_N"])
            return cls(
                A=d["A"], B=d["B"], C=d["C"], D=d["D"],
                input_names=tuple(str(x) for x in d["input_names"]),
                output_names=tuple(str(x) for x in d["output_names"]),
                poles=d["poles"], sample_freqs_hz=d["sample_freqs_hz"],
                holdout_freqs_hz=d["holdout_freqs_hz"],
                band_names=tuple(str(x) for x in d["band_names"]),
                band_limits_hz=d["band_limits_hz"], band_targets_pct=d["band_targets_pct"],
                error_estimate_pct=d["error_estimate_pct"], holdout_error_pct=d["holdout_error_pct"],
                curve_error_pct=d["curve_error_pct"], converged=bool(d["converged"]),
                n_solves=int(d["n_solves"]), name=str(d["name"]),
                grip_force_N=None if np.isnan(grip) else grip,
                meta=json.loads(str(d["metadata_json"])),
            )
        except (KeyError, ValueError, TypeError) as exc:  # incl. JSON errors and bad shapes
            raise ROMFileError(f"{path}: invalid ROM content: {exc!r}") from exc


# ----------------------------------------------------------------------------------------------
# Adaptive reductor
# ----------------------------------------------------------------------------------------------

def log_grid(f_lo: float, f_hi: float, n: int) -> np.ndarray:
    """n frequencies evenly spaced in log f (measured: uneven grids made rational fits fail)."""
    return np.geomspace(f_lo, f_hi, n)


def holdout_frequencies(grid: np.ndarray, fractions: Sequence[float]) -> np.ndarray:
    """Log-midpoints between neighbouring grid samples nearest to the given fractions of the
    log range: as far from fitted samples as the grid allows, where a fit errs most."""
    mids = np.sqrt(grid[1:] * grid[:-1])
    x = (np.log(mids) - np.log(grid[0])) / (np.log(grid[-1]) - np.log(grid[0]))
    idx = sorted({int(np.argmin(np.abs(x - fr))) for fr in fractions})
    return mids[idx]


@dataclass
class _Stage:  # one adaptive step, kept in ReducedModel.meta["history"]
    n_fit: int
    order: int
    estimate_pct: np.ndarray
    holdout_pct: np.ndarray


class VectorFittingReductor:
    """Adaptive relaxed vector fitting of a sampled transfer matrix into a :class:`ReducedModel`.

    ``sampler(f_hz) -> (p, m)`` complex: the direct FE solve, per unit handle acceleration (see
    the module docstring; wrap displacement solvers with :func:`per_acceleration_sampler`).
    ``sampler(0.0)`` must return the static (DC) values; NaN entries leave a curve
    unconstrained at DC. A sampler with a ``prefetch(freqs)`` attribute is first handed the
    initial design (fit + hold-out frequencies) so it can solve them as one batch.

    Parameters: ``f_min_hz``/``f_max_hz`` the log-spaced fitting range, ``low_freqs_hz`` extra
    solves below it, ``n_initial`` initial solves (static + low + log grid), ``holdout_fractions``
    positions of the hold-out solves in the log range, ``max_solves`` budget incl. hold-outs,
    ``order_step`` the n vs n − step comparison, ``max_order`` cap, ``zeta_min`` optional
    damping floor, ``bands`` error bands with targets, ``input_groups`` input columns whose
    curves share a peak (:func:`curve_peaks`; also the fit's weights).
    """

    def __init__(self, sampler: Sampler, input_names: Sequence[str], output_names: Sequence[str], *,
                 f_min_hz: float = 10.0, f_max_hz: float = 5000.0,
                 low_freqs_hz: Sequence[float] = (0.5, 2.0, 5.0), n_initial: int = 30,
                 holdout_fractions: Sequence[float] = (0.25, 0.5, 0.88), max_solves: int = 80,
                 order_step: int = 6, min_order: int = 6, max_order: int = 60,
                 zeta_min: float | None = None, n_iter: int = 15,
                 bands=DEFAULT_BANDS, n_dense: int = 1200, name: str = "finger_rom",
                 grip_force_N: float | None = None, meta: Mapping | None = None,
                 input_groups: Sequence[Sequence[int]] | None = None, verbose: bool = False):
        self.sampler = sampler
        self.input_groups = None if input_groups is None else tuple(tuple(int(j) for j in g)
                                                                    for g in input_groups)
        for g in self.input_groups or ():
            if not g or min(g) < 0 or max(g) >= len(input_names):
                raise ValueError(f"input group {g} is not a set of the {len(input_names)} "
                                 "input columns")
        self.input_names = tuple(input_names)
        self.output_names = tuple(output_names)
        self.f_min_hz, self.f_max_hz = float(f_min_hz), float(f_max_hz)
        self.low_freqs_hz = tuple(float(f) for f in low_freqs_hz)
        self.n_initial = int(n_initial)
        self.holdout_fractions = tuple(holdout_fractions)
        self.max_solves = int(max_solves)
        self.order_step, self.min_order, self.max_order = int(order_step), int(min_order), int(max_order)
        self.zeta_min, self.n_iter = zeta_min, int(n_iter)
        self.bands = tuple(bands)
        self.n_dense = int(n_dense)
        self.name, self.grip_force_N = name, grip_force_N
        self.meta = dict(meta or {})
        self.verbose = verbose
        self.n_solves = 0
        self.history: list[_Stage] = []
        self._samples: dict[float, np.ndarray] = {}
        self._estimate: dict[str, float] | None = None

    # -- sampling --------------------------------------------------------------------------------
    @classmethod
    def from_second_order(cls, model, input_names: Sequence[str] = ("handle_acc_x", "handle_acc_y", "handle_acc_z"),
                          output_names: Sequence[str] | None = None, backend: str = "auto", **kw):
        """Reductor of a ``SecondOrderModel``'s displacement outputs (= transmissibility, i.e.
        acceleration per handle acceleration) through direct solves (:func:`second_order_sampler`).
        Output names default to the model's with ``_x`` → ``_acc_x`` (``distal_acc_x`` ...)."""
        if output_names is None:
            output_names = tuple(_acc_name(n) for n in model.output_names) or \
                tuple(f"y{i}" for i in range(model.n_outputs))
        return cls(second_order_sampler(model, backend), input_names, output_names, **kw)

    def _sample(self, f: float) -> np.ndarray:
        f = float(f)
        if f not in self._samples:
            H = np.asarray(self.sampler(f), dtype=complex)
            shp = (len(self.output_names), len(self.input_names))
            if H.shape != shp:
                raise ValueError(f"sampler({f}) returned shape {H.shape}, expected {shp}")
            if f > 0 and not np.all(np.isfinite(H)):
                raise ValueError(f"sampler({f}) returned non-finite values")
            self._samples[f] = H
            self.n_solves += 1
        return self._samples[f]

    def _stack(self, freqs) -> np.ndarray:
        return np.stack([self._sample(f) for f in freqs])

    # -- fitting -----------------------------------------------------------------------------------
    def _orders(self, n_fit_positive: int) -> list[int]:
        # n ≤ number of complex samples: each curve then has ≥ 2 real equations per unknown
        top = min(self.max_order, 2 * (n_fit_positive // 2))
        return list(range(self.min_order, top + 1, self.order_step)) if top >= self.min_order else [top]

    def _fit_ladder(self, f_fit, H_fit, dc, peaks):
        orders = self._orders(int(np.sum(f_fit > 0)))
        return {n: vector_fit(f_fit, H_fit, n, dc=dc, n_iter=self.n_iter, zeta_min=self.zeta_min,
                              peaks=peaks) for n in orders}

    def _dense(self, f_fit) -> np.ndarray:
        lo = min(float(np.min(f_fit[f_fit > 0])), self.f_min_hz)
        return np.geomspace(lo, self.f_max_hz, self.n_dense)

    def _targets(self) -> np.ndarray:
        return np.array([np.inf if t is None else t for (_, _, _, t) in self.bands])

    def _assess(self, fits, f_dense, peaks):
        """For each n with an n − step partner: the band estimate (n_bands, p, m) and a score
        (max over targeted bands of estimate/target). Returns the best (n, est, score)."""
        evals = {n: fit(f_dense) for n, fit in fits.items()}
        targets = self._targets()[:, None, None]
        best = None
        for n in fits:
            ref = n - self.order_step
            if ref not in fits:
                continue
            est = band_errors_pct(f_dense, evals[n], evals[ref], peaks, self.bands)
            ratio = np.nanmax(np.where(np.isfinite(targets), est / targets, 0.0))
            if best is None or ratio < best[2] * 0.999:
                best = (n, est, ratio, evals[n], evals[ref])
        if best is None:  # too few samples for a pair: nothing can be estimated yet
            n = max(fits)
            return n, np.full((len(self.bands),) + peaks.shape, np.inf), np.inf, evals[n], None
        return best

    def reduce(self) -> ReducedModel:
        """Sample, fit, refine until the targets hold or ``max_solves`` is reached."""
        t0 = time.perf_counter()
        n_log = self.n_initial - 1 - len(self.low_freqs_hz)
        grid = log_grid(self.f_min_hz, self.f_max_hz, n_log)
        f_hold = list(holdout_frequencies(grid, self.holdout_fractions))
        f_fit = sorted({0.0, *self.low_freqs_hz, *grid})
        prefetch = getattr(self.sampler, "prefetch", None)
        if prefetch is not None:  # the initial design is known: let the sampler batch it
            prefetch(sorted(set(f_fit) | set(f_hold)))
        dc = self._sample(0.0)
        targets = self._targets()
        while True:
            ff = np.array(f_fit)
            H_fit = self._stack(ff)
            H_hold = self._stack(f_hold)
            f_dense = self._dense(ff)
            # peaks from data: samples and hold-outs; refined below by the fit's own curve
            peaks = curve_peaks(np.concatenate([H_fit, H_hold]), self.input_groups)
            fits = self._fit_ladder(ff, H_fit, dc, peaks)
            n, est, score, ev_n, ev_ref = self._assess(fits, f_dense, peaks)
            fit = fits[n]
            peaks = np.maximum(peaks, curve_peaks(ev_n, self.input_groups))
            if ev_ref is not None:
                est = band_errors_pct(f_dense, ev_n, ev_ref, peaks, self.bands)
            hold = band_errors_pct(np.array(f_hold), fit(f_hold), H_hold, peaks, self.bands)
            est_b, hold_b = _band_max(est), _band_max(hold)
            self.history.append(_Stage(len(f_fit), n, est_b, hold_b))
            msg = (f"ROM fit: {self.n_solves:3d} solves, {len(f_fit):3d} fitted, order {n:3d}, "
                   f"error estimate {np.round(est_b, 3)} %, hold-outs {np.round(hold_b, 3)} %")
            log.info(msg)
            if self.verbose:
                print(f"[rom] {msg}")
            ok_est = np.all(~np.isfinite(targets) | (est_b <= targets))
            ok_hold = np.all(~np.isfinite(targets) | np.isnan(hold_b) | (hold_b <= targets))
            converged = bool(ok_est and ok_hold)
            if converged or self.n_solves >= self.max_solves:
                break
            if not ok_hold:
                # the estimator missed an error a check found: fit that check (its data is
                # already paid for) and hold back a fresh solve in the same band instead
                b = int(np.nanargmax(np.where(np.isfinite(targets), hold_b / targets, -np.inf)))
                lo, hi = self.bands[b][1], self.bands[b][2]
                cand = [f for f in f_hold if lo <= f <= hi]
                worst = max(cand, key=lambda f: np.max(np.abs(fit([f])[0] - self._sample(f)) / peaks))
                f_hold.remove(worst)
                f_fit = sorted(f_fit + [worst])
                f_hold.append(self._new_point(np.array(f_fit + f_hold), lo, hi))
                continue
            if ev_ref is None:  # no n − step partner yet: fill the widest gap of the log grid
                f_new = self._new_point(np.array(f_fit + f_hold), self.f_min_hz, self.f_max_hz)
            else:
                f_new = self._worst_frequency(f_dense, ev_n, ev_ref, peaks, np.array(f_fit + f_hold))
            f_fit = sorted(f_fit + [f_new])
        curve = np.fmax(est, hold)
        model = self._to_model(fit, np.array(f_fit), np.array(f_hold), est_b, hold_b, curve,
                               converged, time.perf_counter() - t0)
        self._estimate = model.error_pct
        if not converged:
            warnings.warn(f"ROM {self.name!r}: targets not met within {self.max_solves} solves; "
                          f"stated errors {self._estimate}", RuntimeWarning, stacklevel=2)
        return model

    def error_estimate(self) -> dict[str, float]:
        """Stated error per band (% of peak) of the last :meth:`reduce`."""
        if self._estimate is None:
            raise RuntimeError("call reduce() first")
        return dict(self._estimate)

    def _worst_frequency(self, f_dense, ev_n, ev_ref, peaks, taken) -> float:
        """Dense-grid frequency where the n and n − step fits disagree most relative to the
        band target, excluding points within 1 % (in f) of an existing solve."""
        diff = np.max(np.abs(ev_n - ev_ref) / peaks, axis=(1, 2)) * 100.0
        tgt = np.full(f_dense.shape, np.inf)
        for (_, lo, hi, t) in self.bands:
            if t is not None:
                inb = (f_dense >= lo) & (f_dense <= hi)
                tgt[inb] = np.minimum(tgt[inb], t)
        # below the targeted bands errors still matter (DC side), weigh them like the tightest
        tgt[~np.isfinite(tgt)] = np.min(self._targets())
        score = diff / tgt
        near = np.min(np.abs(np.log(f_dense[:, None] / np.maximum(taken[None, :], 1e-300))), axis=1) < 0.01
        score[near] = -1.0
        return float(f_dense[int(np.argmax(score))])

    def _new_point(self, taken: np.ndarray, lo: float, hi: float) -> float:
        """Widest log gap between solves inside [lo, hi]: its log-midpoint."""
        pts = np.unique(np.concatenate([[max(lo, 1e-3), hi], taken[(taken > lo) & (taken < hi)]]))
        gaps = np.diff(np.log(pts))
        k = int(np.argmax(gaps))
        return float(np.sqrt(pts[k] * pts[k + 1]))

    def _to_model(self, fit, f_fit, f_hold, est_b, hold_b, curve, converged, seconds) -> ReducedModel:
        A, B, C, D = realise(fit)
        meta = dict(self.meta)
        meta.update(rom_method="relaxed vector fitting, common poles, 1/peak weights, exact DC",
                    input_groups=None if self.input_groups is None else [list(g) for g in self.input_groups],
                    build_seconds=round(seconds, 3), order_step=self.order_step,
                    zeta_min=self.zeta_min,
                    history=[dict(n_fit=h.n_fit, order=h.order,
                                  estimate_pct=[None if not np.isfinite(x) else float(x) for x in h.estimate_pct],
                                  holdout_pct=[None if not np.isfinite(x) else float(x) for x in h.holdout_pct])
                             for h in self.history])
        return ReducedModel(
            A=A, B=B, C=C, D=D, input_names=self.input_names, output_names=self.output_names,
            poles=fit.poles, sample_freqs_hz=f_fit, holdout_freqs_hz=f_hold,
            band_names=tuple(b[0] for b in self.bands),
            band_limits_hz=np.array([[b[1], b[2]] for b in self.bands], float),
            band_targets_pct=np.array([np.nan if b[3] is None else b[3] for b in self.bands], float),
            error_estimate_pct=est_b, holdout_error_pct=hold_b, curve_error_pct=curve,
            converged=converged, n_solves=self.n_solves, name=self.name,
            grip_force_N=self.grip_force_N, meta=meta)


def _acc_name(name: str) -> str:
    """``distal_x`` → ``distal_acc_x`` (the FMU's signal names for motion outputs)."""
    head, sep, comp = name.rpartition("_")
    return f"{head}_acc_{comp}" if sep and comp in ("x", "y", "z") and not head.endswith("_acc") else name


def _band_max(err: np.ndarray) -> np.ndarray:
    """Max over curves per band; NaN for bands without points."""
    flat = err.reshape(err.shape[0], -1)
    out = np.full(err.shape[0], np.nan)
    has = np.any(np.isfinite(flat), axis=1)
    out[has] = np.nanmax(flat[has], axis=1)
    return out


def fit_fixed(f_hz, H, order: int, input_names, output_names, *, dc=None, n_iter: int = 20,
              zeta_min: float | None = None, name: str = "rom") -> ReducedModel:
    """Non-adaptive fit of given samples into a ReducedModel (no error figures)."""
    fit = vector_fit(np.asarray(f_hz, float), H, order, dc=dc, n_iter=n_iter, zeta_min=zeta_min)
    A, B, C, D = realise(fit)
    return ReducedModel(A=A, B=B, C=C, D=D, input_names=tuple(input_names),
                        output_names=tuple(output_names), poles=fit.poles,
                        sample_freqs_hz=np.asarray(f_hz, float), name=name,
                        meta={"rms_fraction_of_peak": fit.rms})


# ----------------------------------------------------------------------------------------------
# Samplers
# ----------------------------------------------------------------------------------------------

def per_acceleration_sampler(displacement_sampler: Sampler, force_rows: Sequence[int] = (),
                             force_dc: np.ndarray | None = None) -> Sampler:
    """Turn a per-unit-handle-*displacement* sampler into the per-acceleration one the FMU needs.

    Motion rows are unchanged (acceleration/acceleration = displacement/displacement). Force
    rows are divided by −ω². At f = 0 the motion rows come from the static solve and the force
    rows from ``force_dc`` (rows × inputs, the static force per unit quasi-static handle
    acceleration, from a static solve with the inertial load), or NaN (fit unconstrained at DC)
    if it is not given.

    Caution: the force per handle acceleration is finite at DC only if, at DC, the handle
    carries the finger rigidly and no damper acts on absolute velocity. Ground links (the palm's
    K_ground) give force/acc ~ k/s², absolute damping (αM) ~ c/s; neither is a stable ROM. The
    FMU then needs handle displacement/velocity inputs, or relative-motion damping.
    """
    rows = np.asarray(force_rows, dtype=int)

    def sample(f_hz: float) -> np.ndarray:
        H = np.array(displacement_sampler(f_hz), dtype=complex)
        if rows.size:
            if f_hz == 0.0:
                H[rows] = np.nan if force_dc is None else np.asarray(force_dc)
            else:
                H[rows] /= -(2 * np.pi * f_hz) ** 2
        return H
    return sample


def second_order_sampler(model, backend: str = "auto") -> Sampler:
    """Direct solve of a ``SecondOrderModel``: f ↦ Cp [K(ω) + iωC − ω²M]⁻¹ (B_K + iωB_C − ω²B_M),
    the displacement outputs per unit handle displacement (= transmissibility), one
    factorisation for all inputs. f = 0 is the static solve K(0) u = B_K.

    Uses ``fe_core.solvers.factorize`` (PARDISO when MKL loads) and falls back to SuperLU
    (there is no ``fe_core.harmonic.solve_harmonic`` yet to delegate to).
    """
    try:
        from fe_core.solvers import factorize
    except ImportError:  # keep the ROM usable without the FE solver layer
        factorize = None
    import scipy.sparse.linalg as spla

    def sample(f_hz: float) -> np.ndarray:
        w = 2 * np.pi * float(f_hz)
        Z = model.dynamic_matrix(w)
        rhs = model.rhs(w)
        if factorize is not None:
            U = factorize(Z, backend).solve(rhs)
        else:
            U = spla.splu(Z.tocsc()).solve(rhs)
        return np.asarray(model.Cp @ U)
    return sample


# ----------------------------------------------------------------------------------------------
# Reference system for tests and benchmarks: a base-excited 3-D chain with Prony springs
# ----------------------------------------------------------------------------------------------

def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    return q * np.sign(np.diag(r))


@dataclass(frozen=True, eq=False)
class ChainElement:
    """Spring-dashpot between nodes i and j (i = −1: the handle) with dynamic stiffness

        Z_e(s) = K_e [1 + Σ_q g_q τ_q s / (1 + τ_q s)] + s C_e

    (long-term stiffness K_e at DC; a standard-linear-solid internal variable per Prony term:
    the rational form of a Prony series, rising to (1 + Σ g) K_e at high frequency)."""
    i: int
    j: int
    K: np.ndarray
    C: np.ndarray
    g: tuple[float, ...] = ()
    tau_s: tuple[float, ...] = ()

    def Z(self, s: complex) -> np.ndarray:
        visc = sum(g * t * s / (1 + t * s) for g, t in zip(self.g, self.tau_s))
        return self.K * (1 + visc) + s * self.C


@dataclass(frozen=True, eq=False)
class BaseExcitedChain:
    """Masses (3 DOF each) tied by :class:`ChainElement` s to each other and to a rigid handle.

    Exact frequency response in relative coordinates w = u − R u_h (R: rigid translation; no
    element strains under it, so damping acts on relative motion only):

        [Σ_e Z_e(s) + s² M] W(s) = −M R            (W = w / (s² u_h), per handle acceleration)

    Outputs per handle acceleration: motion nodes T = I + s² W_node (T(0) = I); contact force
    of the finger on the handle along ``grip_dir``: Σ_contact dirᵀ Z_e W_j; MCP force of the
    finger on the MCP node: Z_mcp (W_i − W_j). All finite at s = 0.
    """
    masses: np.ndarray
    elements: tuple[ChainElement, ...]
    motion_nodes: tuple[int, ...]
    contact: tuple[int, ...]  # indices into elements
    mcp: int  # index into elements
    grip_dir: np.ndarray
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]

    @property
    def n_dof(self) -> int:
        return 3 * self.masses.size

    def _Z(self, s: complex) -> np.ndarray:
        n = self.n_dof
        Z = np.zeros((n, n), complex)
        for e in self.elements:
            Ze = e.Z(s)
            J = slice(3 * e.j, 3 * e.j + 3)
            Z[J, J] += Ze
            if e.i >= 0:
                I = slice(3 * e.i, 3 * e.i + 3)
                Z[I, I] += Ze
                Z[I, J] -= Ze
                Z[J, I] -= Ze
        return Z + s**2 * np.diag(np.repeat(self.masses, 3))

    def response(self, f_hz: float) -> np.ndarray:
        """Exact transfer matrix (p, 3) per unit handle acceleration at f (f = 0: the DC limit)."""
        s = 2j * np.pi * float(f_hz)
        R = np.tile(np.eye(3), (self.masses.size, 1))
        W = np.linalg.solve(self._Z(s), -np.repeat(self.masses, 3)[:, None] * R)
        rows = [np.eye(3) + s**2 * W[3 * k:3 * k + 3] for k in self.motion_nodes]
        grip = sum(self.grip_dir @ self.elements[c].Z(s) @ W[3 * self.elements[c].j:3 * self.elements[c].j + 3]
                   for c in self.contact)
        rows.append(np.atleast_2d(grip))
        e = self.elements[self.mcp]
        rows.append(e.Z(s) @ (W[3 * e.i:3 * e.i + 3] - W[3 * e.j:3 * e.j + 3]))
        return np.vstack(rows)

    def to_second_order(self):
        """The same chain as a ``SecondOrderModel`` in absolute coordinates (motion outputs
        only): handle elements enter through B_K, B_C, which is why they carry no Prony term."""
        import scipy.sparse as sp
        from fe_core.linear_model import SecondOrderModel
        n = self.n_dof
        K0, C = np.zeros((n, n)), np.zeros((n, n))
        BK, BC = np.zeros((n, 3)), np.zeros((n, 3))
        visco: dict[float, np.ndarray] = {}

        def add(A, e, X):
            J = slice(3 * e.j, 3 * e.j + 3)
            A[J, J] += X
            if e.i >= 0:
                I = slice(3 * e.i, 3 * e.i + 3)
                A[I, I] += X
                A[I, J] -= X
                A[J, I] -= X
        for e in self.elements:
            add(K0, e, e.K)
            add(C, e, e.C)
            if e.i < 0:
                if e.g:
                    raise ValueError("handle elements must not carry Prony terms (rhs has no K_visco part)")
                BK[3 * e.j:3 * e.j + 3] += e.K
                BC[3 * e.j:3 * e.j + 3] += e.C
            for g, t in zip(e.g, e.tau_s):
                Kt = visco.setdefault(t, np.zeros((n, n)))
                add(Kt, e, g * e.K)
        Cp = np.zeros((3 * len(self.motion_nodes), n))
        for r, k in enumerate(self.motion_nodes):
            Cp[3 * r:3 * r + 3, 3 * k:3 * k + 3] = np.eye(3)
        weights = tuple((sp.csr_matrix(Kt), _sls_weight(t)) for t, Kt in visco.items())
        return SecondOrderModel(
            M=sp.diags(np.repeat(self.masses, 3)).tocsr(), C=sp.csr_matrix(C), K0=sp.csr_matrix(K0),
            K_visco=weights, B_K=BK, B_C=BC, Cp=sp.csr_matrix(Cp),
            input_names=("handle_x", "handle_y", "handle_z"),
            output_names=tuple(n for n in self.output_names[:3 * len(self.motion_nodes)]))


def _sls_weight(tau: float):
    """g̃-type weight iωτ/(1 + iωτ) of one internal-variable (Prony) term (times g K_e)."""
    def w(omega):
        x = 1j * np.asarray(omega) * tau
        return x / (1 + x)
    return w


def reference_finger_chain(seed: int = 0, damping: float = 1.0) -> BaseExcitedChain:
    """A finger-like test system: bone and soft-tissue masses per segment, contact springs to the
    handle, DIP/PIP/MCP joints, a palm/arm mass linked to the handle; Prony terms τ = 0.01, 0.4,
    2 s on the soft tissue and joints (g = 0.25, 0.13, 0.2 as Table 1); heavy stiffness-
    proportional damping (ζ ≈ 0.2–0.6 at the resonances, 10–500 Hz). ``damping`` scales it."""
    rng = np.random.default_rng(seed)
    # nodes: 0 d_bone, 1 d_soft, 2 m_bone, 3 m_soft, 4 p_bone, 5 p_soft, 6 palm
    masses = np.array([3e-3, 4e-3, 5e-3, 6e-3, 9e-3, 1.2e-2, 0.25])
    prony = dict(g=(0.25, 0.13, 0.20), tau_s=(0.01, 0.4, 2.0))

    def el(i, j, k, ratio, beta, visc=True):
        Q = _rotation(rng)
        Kd = Q @ np.diag(k * np.array([1.0, ratio, ratio * 0.7])) @ Q.T
        return ChainElement(i, j, Kd, damping * beta * Kd, **(prony if visc else {}))
    elements = (
        el(-1, 1, 4.0e3, 0.5, 6e-4, visc=False),  # 0 contact distal
        el(-1, 3, 5.0e3, 0.5, 6e-4, visc=False),  # 1 contact middle
        el(-1, 5, 7.0e3, 0.5, 5e-4, visc=False),  # 2 contact proximal
        el(1, 0, 6.0e3, 0.6, 5e-4),  # 3 distal soft–bone
        el(3, 2, 7.0e3, 0.6, 5e-4),  # 4 middle soft–bone
        el(5, 4, 1.0e4, 0.6, 4e-4),  # 5 proximal soft–bone
        el(0, 2, 1.5e3, 0.4, 8e-4),  # 6 DIP
        el(2, 4, 2.5e3, 0.4, 8e-4),  # 7 PIP
        el(4, 6, 5.0e3, 0.4, 6e-4),  # 8 MCP
        el(-1, 6, 2.8e4, 0.8, 2e-3, visc=False),  # 9 palm link to the handle
    )
    names = tuple(f"{seg}_acc_{a}" for seg in ("distal", "middle", "proximal") for a in "xyz")
    return BaseExcitedChain(
        masses=masses, elements=elements, motion_nodes=(0, 2, 4), contact=(0, 1, 2), mcp=8,
        grip_dir=np.array([0.0, -1.0, 0.0]),
        input_names=("handle_acc_x", "handle_acc_y", "handle_acc_z"),
        output_names=names + ("grip_force_dyn_N", "mcp_force_x", "mcp_force_y", "mcp_force_z"))
