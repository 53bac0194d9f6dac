"""The reduced basis of the finger cut at the MCP (``fe_core.split.SplitFingerModel``): the
responses the FMU's ROM is fitted to, from a few factorisations instead of ~100 direct solves.

What differs from the sweep's ``ReducedBasisSweep`` (whose machinery this reuses):

- six input columns (handle x/y/z, MCP x/y/z): each expansion point's factorisation gives the
  responses to all six and their ω-derivatives; the load is affine with the viscoelastic
  coupling of the prescribed MCP DOFs, Σ_j w_j(ω) B_j (``affine_terms`` keeps it as terms);
- thirteen outputs: the nine motion rows Cp q and the grip and MCP forces, which are linear in
  (q, u) with coefficients affine in the same weights,

      F(ω) = (Kq + iω Cq − ω² Mq + Σ_j w_j Vq_j) q + (DK + iω DC − ω² DM + Σ_j w_j DV_j) u,

  so every output is y = Σ_k χ_k(ω) C_k q + Σ_k χ_k(ω) D_k u with the motion rows in the χ = 1
  term. The reduced outputs are these terms applied to q = V y (C_k V precomputed: exact for the
  reduced q, no projection error of its own), the input part exactly. The dual basis spans
  Z⁻¹ C_kᵀ of every term, so the dual-weighted estimate E ≈ C(ω)(q − V y) covers the force rows
  as it does the motion rows (the input part has no error).
- the indicator is the ROM's error measure (``fe_core.rom.curve_peaks`` with input groups):
  for each output and vector input (handle, MCP) the estimated |ΔG| of each curve relative to
  the peak over the trial grid of that output's response to the vector, max over curves. G is
  what the FMU outputs per unit acceleration: motion rows as they are (displacement per
  displacement), force rows / ω². Below ``force_floor_Hz`` the force rows are divided by the
  floor's ω² instead: the ROM states no error there (its first band starts at 10 Hz), and per
  acceleration a spring force grows as 1/ω² towards DC, which would make the quasi-static
  band's peak the yardstick of the whole band.

``BandedSplitReducedBasis`` builds one such basis per frequency band (what the ROM stage uses):
every cost of a greedy step grows with the basis size, and one basis over 0.05–5000 Hz grew to
~790 columns.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.sparse as sp

from .reduced_basis import (ReducedBasisSweep, _i_omega, _minus_omega2, _one, group_by_weight)

#: the ROM's vector inputs (columns): handle displacement x, y, z and MCP displacement x, y, z
SPLIT_INPUT_GROUPS = ((0, 1, 2), (3, 4, 5))


@dataclass
class SplitReducedBasis(ReducedBasisSweep):
    """Greedy reduced basis of a ``SplitFingerModel`` (module docstring); construct with
    :meth:`of`. ``solve(f)`` gives all outputs (n_freq, 13, 6) per unit input displacement,
    motion rows then force rows, as ``SplitFingerModel.response`` does;
    ``output_error_estimate(f)`` their estimated error; ``estimate(f)`` the greedy indicator.
    After ``reduce()``, ``last_trial`` = (trial_Hz, Y, E) of the final basis on the trial grid
    (the certified response everywhere in the band, at no extra cost)."""
    split: object = None
    input_groups: tuple = SPLIT_INPUT_GROUPS
    force_floor_Hz: float = 10.0
    n_trial: int = 200
    n_trial_low: int = 16
    peak_floor: np.ndarray | None = None   # (p, m): the peaks are at least these (BandedSplitReducedBasis)

    @classmethod
    def of(cls, split, f_min_Hz: float, f_max_Hz: float, **kw) -> "SplitReducedBasis":
        return cls(model=split.model, f_min_Hz=f_min_Hz, f_max_Hz=f_max_Hz, split=split, **kw)

    def __post_init__(self):
        if self.split is None:
            raise ValueError("SplitReducedBasis needs split= (use SplitReducedBasis.of)")
        super().__post_init__()
        if self.f_min_Hz < self.force_floor_Hz < self.f_max_Hz:
            # ``n_trial`` points in the ROM's bands (from the floor up), ``n_trial_low`` in the
            # quasi-static band below: the cost of a greedy step is linear in the trial points
            # and nothing there resonates
            self.trial_Hz = np.concatenate([
                np.geomspace(self.f_min_Hz, self.force_floor_Hz, self.n_trial_low + 1)[:-1],
                np.geomspace(self.force_floor_Hz, self.f_max_Hz, self.n_trial)])
        self.n_motion = self.model.n_outputs
        self.output_names = tuple(self.model.output_names) + tuple(self.split.forces.names)
        self.last_trial = None
        self._trial_peaks = None

    # ---- the affine outputs --------------------------------------------------------------------

    def _stacked(self, top, force_block):
        """Rows [motion; force] with ``top`` (or zeros) above the force block."""
        nm, nf = self.n_motion_rows(), force_block.shape[0]
        if sp.issparse(force_block):
            t = sp.csr_matrix((nm, force_block.shape[1])) if top is None else sp.csr_matrix(top)
            return sp.vstack([t, force_block], format="csr")
        t = np.zeros((nm, force_block.shape[1])) if top is None else top
        return np.vstack([t, np.asarray(force_block, float)]).reshape(nm + nf, -1)

    def n_motion_rows(self) -> int:
        return self.model.n_outputs

    def _output_terms(self) -> list:
        F = self.split.forces
        terms = [(self._stacked(self.model.Cp, F.Kq), _one),
                 (self._stacked(None, F.Cq), _i_omega),
                 (self._stacked(None, F.Mq), _minus_omega2)]   # ForceOutput: Kq + iωCq − ω²Mq
        terms += [(self._stacked(None, sp.csr_matrix(Vq)), w)
                  for Vq, w in group_by_weight([(sp.csr_matrix(Vq), w) for Vq, _, w in F.visco])]
        return terms

    def _feedthrough_terms(self) -> list:
        F = self.split.forces
        terms = [(self._stacked(None, F.DK), _one), (self._stacked(None, F.DC), _i_omega),
                 (self._stacked(None, F.DM), _minus_omega2)]
        terms += [(self._stacked(None, DV), w)
                  for DV, w in group_by_weight([(np.asarray(DV, float), w)
                                                for _, DV, w in F.visco])]
        return terms

    # ---- the ROM's error measure ---------------------------------------------------------------

    def output_scale(self, f_Hz) -> np.ndarray:
        """(n_freq, p): 1 on the motion rows, 1/max(ω, ω_floor)² on the force rows (per unit
        acceleration, frozen below the floor: module docstring)."""
        f = np.atleast_1d(np.asarray(f_Hz, float))
        w = 2 * np.pi * np.maximum(f, self.force_floor_Hz)
        s = np.ones((f.size, len(self.output_names)))
        s[:, self.n_motion:] = 1.0 / w[:, None] ** 2
        return s

    def _peaks(self, Y, f_Hz) -> np.ndarray:
        from .rom import curve_peaks
        pk = curve_peaks(Y * self.output_scale(f_Hz)[:, :, None], self.input_groups)
        return pk if self.peak_floor is None else np.maximum(pk, self.peak_floor)

    def trial_peaks(self) -> np.ndarray:
        """(p, m) peaks of the scaled reduced response over the trial grid (current basis),
        at least ``peak_floor``."""
        if self._trial_peaks is None or self._trial_peaks[0] != self.V.shape[1]:
            self._trial_peaks = (self.V.shape[1], self._peaks(self.solve(self.trial_Hz),
                                                              self.trial_Hz))
        return self._trial_peaks[1]

    def relative_estimate(self, f_Hz) -> np.ndarray:
        """(n_freq, p, m) estimated |ΔG| / peak of each curve (module docstring)."""
        f = np.atleast_1d(np.asarray(f_Hz, float))
        Y, _, E = self._reduced(f, True)
        if f.shape == self.trial_Hz.shape and np.array_equal(f, self.trial_Hz):
            self.last_trial = (f, Y, E)
            self._trial_peaks = (self.V.shape[1], self._peaks(Y, f))
        elif self._on_grid(f):   # the greedy's working grid: its own peaks (no extra solves)
            return np.abs(E) * self.output_scale(f)[:, :, None] / self._peaks(Y, f)
        return np.abs(E) * self.output_scale(f)[:, :, None] / self.trial_peaks()

    def estimate(self, f_Hz) -> np.ndarray:
        """The greedy indicator (n_freq,): max over outputs and curves of the estimated
        |ΔG| / peak (the ROM's measure)."""
        return self.relative_estimate(f_Hz).max(axis=(1, 2))

    @property
    def basis_sizes(self) -> list:     # as BandedSplitReducedBasis (one band)
        return [int(self.V.shape[1])]

    @property
    def dual_basis_sizes(self) -> list:
        return [int(self.W.shape[1])]

    def transmissibility_estimate(self, f_Hz):   # the sweep's measure does not apply here
        raise NotImplementedError("use relative_estimate / estimate (the ROM's measure)")


class BandedSplitReducedBasis:
    """One ``SplitReducedBasis`` per frequency band (``edges_Hz``, ascending, the first and
    last the range), each certified on its own trial grid in the ROM's measure against the
    peaks of all bands built before it (``peak_floor``; the band with the resonances,
    ``first_band``, is built first, so the others are measured against peaks at least the
    whole range's, as a single basis would be, or smaller: then stricter).

    Why: a single basis over 0.05–5000 Hz reached 790 columns (6 inputs × 8 moments × 17
    points), and everything a greedy step costs grows with the basis: the dense reduced
    solves on the trial grid with its cube, the projections of every new vector with its size
    (n × r × k per affine term). A point in one band adds its columns only to that band's
    basis, whose size stays a fraction of the whole.

    ``solve(f)`` takes each frequency from the basis of its band (a shared edge: the lower
    band); ``last_trial`` concatenates the bands' final trial grids (response and estimate)."""

    def __init__(self, split, edges_Hz, tol: float, first_band: int | None = None,
                 n_trial: Sequence[int] | None = None, initial_Hz: Sequence | None = None,
                 **kw):
        self.edges = np.asarray(edges_Hz, float)
        if self.edges.ndim != 1 or self.edges.size < 2 or np.any(np.diff(self.edges) <= 0):
            raise ValueError("edges_Hz: ascending, at least two")
        self.split, self.tol, self.kw = split, float(tol), kw
        nb = self.edges.size - 1
        self.first_band = (nb // 2) if first_band is None else int(first_band)
        self.n_trial = list(n_trial) if n_trial is not None else [None] * nb
        self.initial_Hz = list(initial_Hz) if initial_Hz is not None else [None] * nb
        self.bands: list = [None] * nb
        self.last_trial = None
        self.prefetch_factorisations = self.prefetch_back_substitutions = 0

    def band_of(self, f_Hz) -> np.ndarray:
        """Band index of each frequency (a shared edge: the lower band)."""
        f = np.atleast_1d(np.asarray(f_Hz, float))
        return np.clip(np.searchsorted(self.edges, f, side="left") - 1, 0, self.edges.size - 2)

    def prefetch_initial(self, workers: int, store: dict) -> None:
        """The moments at every band's initial points, factorised in ``workers`` spawned
        processes (each keeping its PARDISO analysis), into ``store``. Why: those points are
        most of the factorisations, and the direct sampling it replaces batches its solves
        over the same workers."""
        pts = sorted({float(f) for fs in self.initial_Hz if fs is not None for f in fs})
        workers = int(min(workers, len(pts)))
        if workers < 2:
            return
        from .pool import worker_pool
        proto = SplitReducedBasis.of(self.split, float(self.edges[0]), float(self.edges[-1]),
                                     tol=self.tol, **{k: v for k, v in self.kw.items()
                                                      if k in ("backend", "n_moments",
                                                               "dual_moments")})
        # each worker gets every workers-th point (the cost per point is about the same)
        blocks = [pts[k::workers] for k in range(workers)]
        with worker_pool(workers, _moments_worker_init, (proto,)) as ex:
            futs = [ex.submit(_moments_worker_solve, b) for b in blocks]
            for fu in futs:
                res, n_fact, n_back = fu.result()
                store.update(res)
                self.prefetch_factorisations += n_fact
                self.prefetch_back_substitutions += n_back

    def reduce(self, workers: int = 1) -> "BandedSplitReducedBasis":
        nb = len(self.bands)
        order = [self.first_band] + [b for b in range(nb) if b != self.first_band]
        floor, fact, store = None, None, {}
        self.prefetch_factorisations = self.prefetch_back_substitutions = 0
        try:
            self.prefetch_initial(workers, store)
            for b in order:
                kw = dict(self.kw)
                if self.n_trial[b] is not None:
                    kw["n_trial"] = int(self.n_trial[b])
                if self.initial_Hz[b] is not None:
                    kw["initial_Hz"] = tuple(self.initial_Hz[b])
                # the inner edges' moments serve both neighbours (one factorisation); the
                # factorisation object passes on (PARDISO keeps its symbolic analysis)
                rb = SplitReducedBasis.of(self.split, float(self.edges[b]),
                                          float(self.edges[b + 1]), tol=self.tol,
                                          peak_floor=floor, moment_store=store,
                                          share_Hz=tuple(self.edges[1:-1]), **kw)
                rb._fact = fact
                self.bands[b] = rb.reduce(keep_factor=True)
                fact, rb._fact = rb._fact, None
                floor = rb.trial_peaks()
        finally:
            if fact is not None and hasattr(fact, "free"):
                fact.free()
            store.clear()
        self.peaks = floor                        # the peaks over every band's trial grid
        f = np.concatenate([rb.last_trial[0] for rb in self.bands])
        Y = np.concatenate([rb.last_trial[1] for rb in self.bands])
        E = np.concatenate([rb.last_trial[2] for rb in self.bands])
        self.last_trial = (f, Y, E)
        rel = np.abs(E) * self.bands[0].output_scale(f)[:, :, None] / self.peaks
        self.max_trial_estimate = float(rel.max())
        self.converged = self.max_trial_estimate <= self.tol
        return self

    def _by_band(self, f_Hz, fn):
        f = np.atleast_1d(np.asarray(f_Hz, float))
        b = self.band_of(f)
        out = None
        for k in np.unique(b):
            idx = np.flatnonzero(b == k)
            part = fn(self.bands[k], f[idx])
            if out is None:
                out = np.zeros((f.size,) + part.shape[1:], part.dtype)
            out[idx] = part
        return out

    def solve(self, f_Hz) -> np.ndarray:
        return self._by_band(f_Hz, lambda rb, f: rb.solve(f))

    def output_error_estimate(self, f_Hz) -> np.ndarray:
        return self._by_band(f_Hz, lambda rb, f: rb.output_error_estimate(f))

    def output_scale(self, f_Hz) -> np.ndarray:
        return self.bands[0].output_scale(f_Hz)

    def trial_peaks(self) -> np.ndarray:
        return self.peaks

    def free(self) -> None:   # reduce() already freed the factorisation
        for rb in self.bands:
            if rb is not None:
                rb.free()

    @property
    def n_factorisations(self) -> int:
        return self.prefetch_factorisations + sum(rb.n_factorisations for rb in self.bands)

    @property
    def n_back_substitutions(self) -> int:
        return (self.prefetch_back_substitutions
                + sum(rb.n_back_substitutions for rb in self.bands))

    @property
    def expansion_Hz(self) -> list:
        return sorted(f for rb in self.bands for f in rb.expansion_Hz)

    @property
    def basis_sizes(self) -> list:
        return [int(rb.V.shape[1]) for rb in self.bands]

    @property
    def dual_basis_sizes(self) -> list:
        return [int(rb.W.shape[1]) for rb in self.bands]


_MOMENTS_WORKER: dict = {}


def _moments_worker_init(rb: SplitReducedBasis) -> None:
    from .harmonic import pin_worker_threads
    pin_worker_threads()
    _MOMENTS_WORKER["rb"] = rb


def _moments_worker_solve(freqs):
    """{f: (U, Psi)} at each of freqs (one factorisation each, the analysis kept), and the
    factorisations and back-substitutions it took."""
    rb = _MOMENTS_WORKER["rb"]
    f0, b0 = rb.n_factorisations, rb.n_back_substitutions
    try:
        out = {float(f): rb._expansion_moments(float(f)) for f in freqs}
    finally:
        rb.free()
    return out, rb.n_factorisations - f0, rb.n_back_substitutions - b0
