"""The finger FMU's reduced model (its design, fit and error measure) and the assembled
python-control model of finger ROM + palm/arm (+ shaker).

Pure functions: the cached stages that call them are ``fingervib.stages.rom`` (the fit),
``fingervib.stages.fmu`` and ``fingervib.stages.cosim_check``. (Over 500 lines: the assembly's
channels and error measure are defined by the ROM's input/output layout — ``ROM_INPUTS``,
``INPUT_GROUPS``, the integrated inputs — kept here with it; the reduced-basis sampler made it
grow, and the python-control assembly is the part to move out next.)

The finger FMU's ROM (one per grip level)
-----------------------------------------
The finger is the split model of ``fe_core.split`` (palm/arm removed, MCP motion prescribed).
FMU contract: inputs ``handle_acc_*``, ``mcp_acc_*`` (m/s²); outputs ``distal/middle/
proximal_acc_*`` (m/s²), ``grip_force_dyn_N`` and ``mcp_force_*`` (N, force of the finger on
the palm, the sign of ``lumped.palm_arm``'s ``mcp_force`` input).

Why not one stable LTI system from accelerations to all outputs: per unit *acceleration* a
force behaves like k/s² (spring forces follow the displacement difference of handle and MCP)
and c/s (α M and the covering's dashpots damp absolute velocity) at DC, and the MCP force has
an inertial part −m·a up to the top of the band (the proximal bone rides on the MCP). Neither
a pole at s = 0 nor a feedthrough is a stable, strictly proper ROM. The design:

1. **Exact kinematics in the FMU.** The stepper integrates each acceleration input to velocity
   and displacement (v̇ = a, u̇ = v, zero initial conditions: the finger starts at rest in the
   preloaded state); with the input held over a step this is exact (``fmu_src.stepper``). The
   stored ROM is stable and takes ``[u (6), v (6), a (6)]``.
2. **One fit, common poles**, of the direct solves (adaptive relaxed vector fitting,
   ``fe_core.rom.VectorFittingReductor``) of

       motion rows:  T(s)    = segment displacement per unit input displacement
                              (= acceleration per acceleration; T(0) from the static solve)
       force rows:   Q(s)    = H_F(s) / π(s),   π(s) = (s + ω₁)(s + ω₂)(s + ω₃)

   H_F the force per unit input displacement (finite at DC: the static solve; ~ s² at high
   frequency). ω₁,₂ = 2π·(2, 5) Hz below the band and ω₃ = 2π·20 kHz above it, so that in
   10–5000 Hz Q ≈ (H_F/s²)/(s + ω₃): the fit's %-of-peak error is the error of the force per
   acceleration the FMU outputs, while Q stays finite at DC and strictly proper.
3. **Exact algebra back** (realisation x' = A x + B u driven by the displacement u): with
   s^k (sI − A)⁻¹ B = A^k (sI − A)⁻¹ B + Σ_{i<k} A^{k−1−i} B s^i,

       y_motion = T(s) s² u = C A² x + C A B u + C B v
       y_force  = π(s) Q(s) u = C π(A) x + d₀ u + d₁ v + d₂ a,
       d₂ = C B,  d₁ = C A B + c₂ C B,  d₀ = C A² B + c₂ C A B + c₁ C B     (π = s³ + c₂s² + c₁s + c₀)

   d₀, d₁ multiply integrator states (no feedthrough from the FMU's inputs). The inertial term
   d₂ a is realised through a first-order lag at f_ft = 1 MHz (ż = 2πf_ft (a − z), y = d₂ z):
   strictly proper, so the FMU has no direct feedthrough and no algebraic loop with a palm
   block; in-band error ≤ f/f_ft of that term (0.1 % at 1 kHz); at a 50 µs step the lag has
   settled within the step (e^{−314}).

Errors (``ReducedModel.error_pct``): the FMU's own transfer functions (per unit
acceleration) over 10–5000 Hz against direct solves never used in the fit (hold-outs of the
reductor + extra validation solves), max over curves, per band, each curve's error in % of the
peak of its output's response to the vector input it is a component of (handle acceleration,
MCP acceleration: ``INPUT_GROUPS``, ``fe_core.rom.curve_peaks``), i.e. of what that output
does for a unit acceleration in any direction. Why not each curve's own peak: the normal grip
force per handle motion along the handle's axis is ~0.05 % of its response across the axis;
against that near-zero curve's own peak an absolute error of 2e-5 N per m/s² read as 3 % (on
the coarse 15 N finger with contact on the P2 skin nodes, where every other curve was within
0.5 %), and the figure would change with the frame the components are written in. The per-curve
figures are kept in ``meta["per_curve_peak_error_pct"]``.
"""
from __future__ import annotations

import logging
import time
from typing import Callable, Sequence

import numpy as np

from fmu_src import romdata

log = logging.getLogger(__name__)

AXES = ("x", "y", "z")
ACC_INPUTS = romdata.HANDLE_INPUTS + romdata.MCP_INPUTS
VEL_INPUTS = tuple(f"{p}_vel_{a}" for p in ("handle", "mcp") for a in AXES)
DISP_INPUTS = tuple(f"{p}_disp_{a}" for p in ("handle", "mcp") for a in AXES)
ROM_INPUTS = DISP_INPUTS + VEL_INPUTS + ACC_INPUTS
MOTION_OUTPUTS = romdata.SEGMENT_OUTPUTS
FORCE_OUTPUTS = (romdata.GRIP_DYN_OUTPUT,) + romdata.MCP_FORCE_OUTPUTS
OUTPUTS = MOTION_OUTPUTS + FORCE_OUTPUTS
#: (acc, vel, disp) triples the FMU stepper integrates (romdata ``integrated_inputs``)
INTEGRATED = tuple(zip(ACC_INPUTS, VEL_INPUTS, DISP_INPUTS))

FORCE_WEIGHT_HZ = (2.0, 5.0, 20000.0)
#: the fitted inputs (ROM_INPUTS[:6]) as two vectors: handle displacement x, y, z and MCP
#: displacement x, y, z; an output's curves of one vector share its peak (module docstring)
INPUT_GROUPS = ((0, 1, 2), (3, 4, 5))
FEEDTHROUGH_LAG_HZ = 1.0e6
BANDS = (("below_10Hz", 0.0, 10.0, None), ("10_1000Hz", 10.0, 1000.0, 1.0),
         ("1_5kHz", 1000.0, 5000.0, 3.0))
ROM_CODE_VERSION = "system-rom-7"  # 2: 24 validation solves; 3: orders 54-90, 20 VF iterations;
# 4: errors and fit weights per output and vector input (INPUT_GROUPS); 5: 80 initial solves;
# 6: samples from the reduced basis or direct solves (config [solver] rom_sampling);
# 7: the reduced basis per band (ROM_RB_BANDS)


# ----------------------------------------------------------------------------------------------
# Sampling and the fitted quantity
# ----------------------------------------------------------------------------------------------

def force_weight_coeffs(weight_hz: Sequence[float] = FORCE_WEIGHT_HZ) -> np.ndarray:
    """Monic coefficients [1, c₂, c₁, c₀] of π(s) = Π (s + 2π f_k)."""
    return np.poly(-2 * np.pi * np.asarray(weight_hz, float)).real


def finger_sampler(split, backend: str = "auto",
                   weight_hz: Sequence[float] = FORCE_WEIGHT_HZ,
                   workers: int = 1) -> Callable[[float], np.ndarray]:
    """f (Hz) ↦ the fitted quantity (13, 6): motion rows T (displacement per displacement),
    force rows H_F / π(2πif). One direct solve of the split finger per new frequency (memoised;
    ``sampler.samples`` holds the raw per-displacement responses).

    ``sampler.prefetch(freqs)`` solves the new ones among ``freqs`` as one batch over
    ``workers`` processes (``SplitFingerModel.responses``): the reductor's initial design and
    each validation round are known in advance, only the adaptive solves come one by one."""
    coeffs = force_weight_coeffs(weight_hz)
    cache: dict[float, np.ndarray] = {}
    nm = len(split.model.output_names)

    def prefetch(freqs) -> None:
        new = sorted({float(f) for f in freqs} - set(cache))
        if new:
            cache.update(zip(new, split.responses(new, backend, workers)))

    def sample(f_hz: float) -> np.ndarray:
        f = float(f_hz)
        if f not in cache:
            cache[f] = split.response(f, backend)
        H = cache[f].copy()
        H[nm:] /= np.polyval(coeffs, 2j * np.pi * f)
        return H
    def direct_responses(freqs) -> np.ndarray:
        prefetch(freqs)
        return np.stack([cache[float(f)] for f in freqs])
    sample.samples = cache
    sample.direct = cache           # every sample is a direct solve
    sample.prefetch = prefetch
    sample.direct_responses = direct_responses
    sample.facts = lambda: {"method": "direct", "n_direct_solves": len(cache),
                            "n_reduced_samples": 0}
    return sample


#: the ROM sampling's reduced basis, one per band (``BandedSplitReducedBasis``): band edges,
#: trial points and initial expansion points per band (the inner edges in both neighbours,
#: factorised once; the initial points over the solver workers), the 10–300 Hz band (the
#: resonances) built first. Why bands: one basis over 0.05–5000 Hz grew to 789 columns (17
#: points × 6 inputs × 8 moments) and its dense reduced solves and projections, not the
#: factorisations, were the cost (coarse 30 N: 284 of 323 s, loaded). Per band (these
#: settings, coarse 30 N, load 7–10, serial): 18 factorisations, bases of 141 / 238 / 288 /
#: 240 columns, the ROM within 0.43 / 0.16 % of peak (10–1000 Hz / 1–5 kHz) of 12 fresh direct
#: solves, as the direct-sampled ROM (0.42 / 0.16 %; at load 2–3.6 184 s against 76 s direct);
#: default 30 N (initial points over two workers, load 7–10): 15 factorisations, 813 columns in all, the ROM stage 512 s against 1187 s with
#: 108 direct solves, both within 0.19–0.20 / 0.05 % of 12 fresh direct solves;
#: bench/bench_rom_sampling.py.
ROM_RB_BANDS = {"edges_hz": (0.05, 10.0, 300.0, 1500.0, 5000.0), "first_band": 1,
                "n_trial": (16, 70, 50, 60),
                "initial_hz": ((0.1, 0.7, 10.0), (25.0, 80.0, 200.0, 300.0),
                               (300.0, 500.0, 1000.0, 1500.0), (1500.0, 2000.0, 3500.0, 5000.0)),
                "points_per_step": 2}


def reduced_basis_sampler(split, tol: float, backend: str = "auto",
                          weight_hz: Sequence[float] = FORCE_WEIGHT_HZ, workers: int = 1,
                          f_min_hz: float = 0.05, f_max_hz: float = 5000.0,
                          verbose: bool = False, bands: dict | None = ROM_RB_BANDS,
                          **rb_kw) -> Callable[[float], np.ndarray]:
    """:func:`finger_sampler`'s interface answered from greedy reduced bases of the split
    finger (``fe_core.reduced_basis_split.BandedSplitReducedBasis`` with ``bands``, default
    :data:`ROM_RB_BANDS`; ``bands=None``: one ``SplitReducedBasis`` on [f_min_hz, f_max_hz]),
    certified to ``tol`` in the ROM's own error measure on the trial grids: every positive
    frequency is a small dense solve. f = 0 is the direct static solve
    (the ROM's exact DC constraint: rigid-body entries 1 to 1e-16, module docstring of
    ``fe_core.split``).

    ``sampler.direct_responses(freqs)``: fresh direct solves (the ROM's validation), which then
    replace the reduced samples there (``sampler.direct``); ``sampler.rb`` the reductor
    (``last_trial``: its response and error estimate on the trial grid); ``sampler.facts()``
    the counts for the ROM's meta."""
    from fe_core.reduced_basis_split import BandedSplitReducedBasis, SplitReducedBasis
    coeffs = force_weight_coeffs(weight_hz)
    t0 = time.perf_counter()
    if bands is None:   # one basis over [f_min_hz, f_max_hz]
        opts = dict(n_initial=8, points_per_step=3)
        opts.update(rb_kw)
        rb = SplitReducedBasis.of(split, f_min_hz, f_max_hz, tol=tol, backend=backend,
                                  progress=verbose, **opts).reduce()
    else:
        b = dict(bands)
        b.update(rb_kw)
        edges = b.pop("edges_hz")
        if not (edges[0] <= f_min_hz and edges[-1] >= f_max_hz):
            raise ValueError(f"ROM sampling bands {edges} do not cover {f_min_hz}–{f_max_hz} Hz")
        rb = BandedSplitReducedBasis(split, edges, tol, backend=backend, progress=verbose,
                                     initial_Hz=b.pop("initial_hz", None), **b).reduce(workers)
    build_s = time.perf_counter() - t0
    log.info(f"ROM sampling: reduced basis of {rb.basis_sizes} columns from "
             f"{rb.n_factorisations} factorisations, estimate {rb.max_trial_estimate:.2e} "
             f"[{build_s:.1f} s]")
    cache: dict[float, np.ndarray] = {}
    direct: dict[float, np.ndarray] = {}
    nm = len(split.model.output_names)

    def prefetch(freqs) -> None:
        new = sorted({float(f) for f in freqs} - set(cache))
        pos = [f for f in new if f > 0]
        if pos:
            cache.update(zip(pos, rb.solve(np.array(pos))))
        if 0.0 in new:
            cache[0.0] = direct[0.0] = split.response(0.0, backend)

    def sample(f_hz: float) -> np.ndarray:
        f = float(f_hz)
        if f not in cache:
            prefetch([f])
        H = cache[f].copy()
        H[nm:] /= np.polyval(coeffs, 2j * np.pi * f)
        return H

    def direct_responses(freqs) -> np.ndarray:
        new = sorted({float(f) for f in freqs} - set(direct))
        if new:
            direct.update(zip(new, split.responses(new, backend, workers)))
        cache.update({f: direct[f] for f in map(float, freqs)})
        return np.stack([direct[float(f)] for f in freqs])

    def facts() -> dict:
        return {"method": "reduced_basis", "tolerance": float(tol),
                "n_direct_solves": len(direct), "n_reduced_samples": len(set(cache) - set(direct)),
                "factorisations": int(rb.n_factorisations),
                "back_substitutions": int(rb.n_back_substitutions),
                "basis_size": int(sum(rb.basis_sizes)),
                "estimator_basis_size": int(sum(rb.dual_basis_sizes)),
                "band_basis_sizes": list(rb.basis_sizes),
                "expansion_hz": [round(float(f), 4) for f in rb.expansion_Hz],
                "converged": bool(rb.converged),
                "max_estimated_error_pct_of_peak": round(100 * float(rb.max_trial_estimate), 5),
                "build_s": round(build_s, 2)}
    sample.samples = cache
    sample.direct = direct
    sample.prefetch = prefetch
    sample.direct_responses = direct_responses
    sample.rb = rb
    sample.facts = facts
    return sample


def per_acceleration_direct(H_disp: np.ndarray, f_hz, n_motion: int = 9) -> np.ndarray:
    """The FMU's transfer functions (per unit acceleration) from direct per-displacement
    responses (K, p, 6): motion rows unchanged, force rows / (iω)²."""
    s = 2j * np.pi * np.asarray(f_hz, float)
    G = np.array(H_disp, dtype=complex)
    G[:, n_motion:] /= (s**2)[:, None, None]
    return G


# ----------------------------------------------------------------------------------------------
# From the fit to the FMU ROM
# ----------------------------------------------------------------------------------------------

def assemble_fmu_matrices(A, B, C, n_motion: int = 9, weight_hz=FORCE_WEIGHT_HZ,
                          lag_hz: float = FEEDTHROUGH_LAG_HZ):
    """(A, B, C, D) of the stored ROM (inputs ``ROM_INPUTS`` = [u, v, a]) from the fitted
    realisation (A, B, C) of [T; Q] driven by the displacement u (module docstring, step 3)."""
    A, B, C = (np.asarray(x, float) for x in (A, B, C))
    n, m = B.shape
    _, c2, c1, c0 = force_weight_coeffs(weight_hz)
    Cm, Cf = C[:n_motion], C[n_motion:]
    AB = A @ B
    A2B = A @ AB
    # motion: s² T(s)
    Cm_out = Cm @ A @ A
    Dm_u, Dm_v = Cm @ AB, Cm @ B
    # force: π(s) Q(s); π(A) as a product of factors (better conditioned than the expansion)
    piA = np.eye(n)
    for fk in weight_hz:
        piA = piA @ (A + 2 * np.pi * fk * np.eye(n))
    Cf_out = Cf @ piA
    d2 = Cf @ B
    d1 = Cf @ AB + c2 * d2
    d0 = Cf @ A2B + c2 * (Cf @ AB) + c1 * d2
    pl = 2 * np.pi * lag_hz
    nf = C.shape[0] - n_motion
    At = np.block([[A, np.zeros((n, m))], [np.zeros((m, n)), -pl * np.eye(m)]])
    Bt = np.zeros((n + m, 3 * m))
    Bt[:n, :m] = B                      # x driven by the displacement
    Bt[n:, 2 * m:] = pl * np.eye(m)     # the lag by the acceleration
    Ct = np.zeros((C.shape[0], n + m))
    Ct[:n_motion, :n] = Cm_out
    Ct[n_motion:, :n] = Cf_out
    Ct[n_motion:, n:] = d2
    Dt = np.zeros((C.shape[0], 3 * m))
    Dt[:n_motion, :m], Dt[:n_motion, m:2 * m] = Dm_u, Dm_v
    Dt[n_motion:, :m], Dt[n_motion:, m:2 * m] = d0, d1
    assert nf == C.shape[0] - n_motion
    return At, Bt, Ct, Dt


def fmu_transfer(rom, f_hz) -> np.ndarray:
    """Transfer functions (K, p, 6) of the FMU (per unit acceleration input) from a stored ROM
    with inputs [u, v, a]: G(s) = H_u(s)/s² + H_v(s)/s + H_a(s)."""
    f = np.atleast_1d(np.asarray(f_hz, float))
    s = 2j * np.pi * f
    H = rom.frequency_response(f)
    m = H.shape[2] // 3
    return (H[:, :, :m] / (s**2)[:, None, None] + H[:, :, m:2 * m] / s[:, None, None]
            + H[:, :, 2 * m:])


def fmu_errors_pct(G_rom: np.ndarray, G_ref: np.ndarray, f_hz, peaks, bands=BANDS) -> np.ndarray:
    """max |G_rom − G_ref| / peak × 100 per band (n_bands,) over curves; NaN: no frequency."""
    from fe_core.rom import band_errors_pct, band_max
    return band_max(band_errors_pct(np.asarray(f_hz, float), G_rom, G_ref, peaks, bands))


def _fresh_frequencies(taken: np.ndarray, n: int, shift: int = 0) -> np.ndarray:
    """n frequencies in 10–5000 Hz, evenly spaced in log f and each at the log-midpoint of the
    gap between solves it falls in (never a solved frequency); ``shift`` moves the grid."""
    t = np.unique(np.concatenate([taken[(taken > 10.0) & (taken < 5000.0)], [10.0, 5000.0]]))
    x = np.log(10.0) + (np.arange(n) + 0.5 + 0.31 * shift) % n / n * np.log(500.0)
    out = []
    for xi in np.sort(x):
        k = int(np.clip(np.searchsorted(np.log(t), xi), 1, t.size - 1))
        out.append(float(np.sqrt(t[k - 1] * t[k])))
    return np.array(sorted(set(out)))


# ----------------------------------------------------------------------------------------------
# rom_stage
# ----------------------------------------------------------------------------------------------

#: fresh direct validation solves per round: direct sampling (all samples are direct, the
#: validation is the only check between them) and reduced-basis sampling (the certified
#: reduced response on its dense trial grid checks the ROM everywhere in between; the direct
#: solves check that response itself)
N_VALIDATION = {"direct": 24, "reduced_basis": 8}


def build_finger_rom(split, grip_N: float | None = None, backend: str = "auto", *,
                     method: str = "direct", rb_tolerance: float = 5e-4,
                     n_validation: int | None = None, max_rounds: int = 3, verbose: bool = False,
                     workers: int = 1, **reductor_kw):
    """Fit the finger FMU's ROM of a split model (module docstring) and state its errors.

    Returns a ``fe_core.rom.ReducedModel`` with inputs ``ROM_INPUTS``, outputs ``OUTPUTS``;
    ``holdout_error_pct`` = ``error_estimate_pct`` (hence ``error_pct``) are the FMU-level
    errors of the final model against ``n_validation`` fresh direct solves it was never fitted
    to (log-midpoints between solves in 10–5000 Hz). If a target is missed, those solves join
    a refit (from the current poles) and a new fresh set checks it, up to ``max_rounds``.
    The reductor's own n vs n − 6 estimate and hold-out figures are in ``meta``.

    ``method``: where the samples come from. ``"direct"``: a direct solve each
    (:func:`finger_sampler`). ``"reduced_basis"``: the split finger's reduced basis
    (:func:`reduced_basis_sampler`, certified to ``rb_tolerance``), so only DC and the
    validation solves are direct; the stated error per band is then the larger of the error
    against the fresh direct solves and (ROM − reduced response + the reduced basis' estimated
    error) on its trial grid in 10–5000 Hz, i.e. it covers the frequencies between the direct
    checks too. Both figures are in ``meta['validation']``, the counts in ``meta['sampling']``.

    Why 24 validation solves (~16 in 10–1000 Hz, 0.12 decade apart): with 8 the stated error
    of the preloaded 10 N coarse finger was 0.49 % of peak while a direct solve at 180 Hz,
    between two validation points, showed 1.05 %.
    Why orders 54–90 and 20 vector-fitting iterations: on the coarse 15 N finger with the wide
    HCT discs (FingerGeometry.hct_radius_fraction 0.6) orders ≤ 78 with 12 iterations ended
    at 1.06 % of peak in 10–1000 Hz after three rounds (more solves, n_initial 80: 1.57 %);
    these settings reached 0.98 % / 2.08 % at order 84 in 280 s.
    Why 80 initial solves (73 log-spaced in 10–5000 Hz, was 62): the co-simulation's 2 %
    relative check at 1 kHz, where the transmissibility is 4–6 % of its peak. On the coarse
    P2-contact states at 50 N, 62 gave 0.80 % of peak in 10–1000 Hz but 1.38 / 1.90 % relative
    (middle / proximal, python-control vs direct) at 1 kHz, and the co-simulation missed 2 %
    there; 80 gave 0.31 % of peak and 0.33 / 0.19 % at 1 kHz (108 solves instead of 91; 15 N
    0.17 %, 30 N 0.50 % of peak, ≤ 0.66 % relative at 550–1000 Hz).
    """
    from fe_core.rom import ReducedModel, VectorFittingReductor, curve_peaks
    t0 = time.perf_counter()
    if method == "reduced_basis":
        sampler = reduced_basis_sampler(split, rb_tolerance, backend, workers=workers,
                                        verbose=verbose)
    elif method == "direct":
        sampler = finger_sampler(split, backend, workers=workers)
    else:
        raise ValueError(f"ROM sampling method {method!r}: 'direct' or 'reduced_basis'")
    n_validation = N_VALIDATION[method] if n_validation is None else int(n_validation)
    kw = dict(f_min_hz=10.0, f_max_hz=5000.0, low_freqs_hz=(0.05, 0.2, 0.5, 1.0, 2.0, 5.0),
              n_initial=80, holdout_fractions=(0.2, 0.45, 0.7, 0.9), max_solves=110,
              min_order=54, max_order=90, n_iter=20, bands=BANDS)
    kw.update(reductor_kw)
    red = VectorFittingReductor(sampler, ROM_INPUTS[:6], OUTPUTS, name="finger_fe_rom",
                                grip_force_N=grip_N, input_groups=INPUT_GROUPS, verbose=verbose,
                                **kw)
    fit_rom = red.reduce()
    from fe_core.rom import ReducedModel as _RM, vector_fit, realise
    order = int(fit_rom.order)
    fit_A, fit_B, fit_C, poles = fit_rom.A, fit_rom.B, fit_rom.C, fit_rom.poles
    targets = np.array([np.inf if b[3] is None else b[3] for b in BANDS])
    # validation rounds: fresh solves between the samples; if a target is missed they join the
    # fit (a refit of every solve so far) and the next round is checked on new fresh solves
    for rnd in range(max_rounds):
        taken = np.array(sorted(sampler.samples))
        f_val = _fresh_frequencies(taken, n_validation, shift=rnd)
        H_val = sampler.direct_responses(f_val)
        G_ref = per_acceleration_direct(H_val, f_val)
        A, B, C, D = assemble_fmu_matrices(fit_A, fit_B, fit_C)
        stored = _RM(A=A, B=B, C=C, D=D, input_names=ROM_INPUTS, output_names=OUTPUTS,
                     poles=poles, sample_freqs_hz=fit_rom.sample_freqs_hz)
        f_all = np.array(sorted(f for f in sampler.samples if f >= 10.0))
        G_all = per_acceleration_direct(np.stack([sampler.samples[f] for f in f_all]), f_all)
        G_dense = fmu_transfer(stored, np.geomspace(10.0, 5000.0, 600))
        peaks = np.maximum(curve_peaks(G_all, INPUT_GROUPS), curve_peaks(G_dense, INPUT_GROUPS))
        G_rom = fmu_transfer(stored, f_val)
        err_val = fmu_errors_pct(G_rom, G_ref, f_val, peaks)
        # the same errors against each curve's own peak, for the record (module docstring)
        err_curve = fmu_errors_pct(G_rom, G_ref, f_val,
                                   np.maximum(curve_peaks(G_all), curve_peaks(G_dense)))
        err_direct = err_val
        rb_check = None
        if method == "reduced_basis":
            rb_check = _reduced_basis_check(sampler.rb, stored, peaks)
            # the stated error: the fresh direct solves, and everywhere in between the ROM
            # against the reduced response plus that response's own estimated error
            err_val = np.fmax(err_direct, rb_check["error_pct"] + rb_check["rb_estimate_pct"])
        msg = (f"ROM validation round {rnd}: {len(f_val)} fresh direct solves, order {order}, "
               f"errors {np.round(err_direct, 3)} % of peak"
               + ("" if rb_check is None else
                  f"; against the reduced basis on {rb_check['n_freqs']} frequencies "
                  f"{np.round(rb_check['error_pct'], 3)} % (+ its estimate "
                  f"{np.round(rb_check['rb_estimate_pct'], 4)} %)"))
        log.info(msg)
        if verbose:
            print(f"[rom] {msg}")
        if np.all(np.isnan(err_val) | (err_val <= targets)) or rnd == max_rounds - 1:
            break
        if rb_check is not None:
            # the reduced response's worst frequency of each missed band joins the fit too
            for b, fw in enumerate(rb_check["worst_hz"]):
                if np.isfinite(targets[b]) and err_val[b] > targets[b] and fw is not None:
                    sampler(fw)
        f_fit = np.array(sorted(sampler.samples))
        data = np.stack([sampler(f) for f in f_fit])
        from fe_core.rom import split_poles
        fit_peaks = curve_peaks(data, INPUT_GROUPS)   # the reductor's weights
        cands = [vector_fit(f_fit, data, order, n_iter=kw["n_iter"], zeta_min=kw.get("zeta_min"),
                            init=split_poles(poles), peaks=fit_peaks)]
        if order + 6 <= min(kw["max_order"] + 6, 2 * (int(np.sum(f_fit > 0)) // 2)):
            cands.append(vector_fit(f_fit, data, order + 6, n_iter=kw["n_iter"],
                                    zeta_min=kw.get("zeta_min"), peaks=fit_peaks))
        fit = min(cands, key=lambda c: c.rms)  # the refit continues from the current poles
        order = fit.order
        fit_A, fit_B, fit_C, _ = realise(fit)
        poles = fit.poles
    from fe_core.rom import band_errors_pct
    curve = band_errors_pct(f_val, G_rom, G_ref, peaks, BANDS)
    meta = dict(fit_rom.meta)
    meta.update(
        rom_design="motion T per acceleration; forces H_F/pi(s) per displacement; exact "
                   "integrators in the FMU stepper; inertial feedthrough through a 1 MHz lag",
        force_weight_hz=list(FORCE_WEIGHT_HZ), feedthrough_lag_hz=FEEDTHROUGH_LAG_HZ,
        integrated_inputs=[list(t) for t in INTEGRATED],
        fit_error_estimate_pct=[None if not np.isfinite(x) else float(x) for x in fit_rom.error_estimate_pct],
        fit_holdout_error_pct=[None if not np.isfinite(x) else float(x) for x in fit_rom.holdout_error_pct],
        validation={"freqs_hz": f_val.tolist(),
                    "error_pct": _listed(err_direct),
                    "stated_error_pct": _listed(err_val),
                    **({} if rb_check is None else {"reduced_basis_check": {
                        "n_freqs": rb_check["n_freqs"],
                        "error_pct": _listed(rb_check["error_pct"]),
                        "rb_estimate_pct": _listed(rb_check["rb_estimate_pct"])}})},
        sampling=sampler.facts(),
        error_normalisation="per output and vector input (INPUT_GROUPS)",
        per_curve_peak_error_pct=[None if not np.isfinite(x) else float(x) for x in err_curve],
        n_direct_solves=len(sampler.direct), n_reduced_samples=len(set(sampler.samples)
                                                                   - set(sampler.direct)),
        fit_order=order,
        rom_seconds=round(time.perf_counter() - t0, 2),
        direct_solve_s=(round((time.perf_counter() - t0) / max(len(sampler.samples), 1), 3)
                        if method == "direct" else None))
    targets = np.array([np.nan if b[3] is None else b[3] for b in BANDS])
    meta["validation_rounds"] = rnd + 1
    ok = np.all(np.isnan(targets) | np.isnan(err_val) | (err_val <= targets))
    return ReducedModel(
        A=A, B=B, C=C, D=D, input_names=ROM_INPUTS, output_names=OUTPUTS, poles=poles,
        sample_freqs_hz=np.array(sorted(set(sampler.samples) - set(map(float, f_val)))),
        holdout_freqs_hz=f_val,
        band_names=tuple(b[0] for b in BANDS),
        band_limits_hz=np.array([[b[1], b[2]] for b in BANDS]), band_targets_pct=targets,
        error_estimate_pct=err_val,  # the final model's error on solves it never saw
        holdout_error_pct=err_val, curve_error_pct=curve, converged=bool(ok and fit_rom.converged),
        n_solves=len(sampler.samples), name="finger_fe_rom", grip_force_N=grip_N, meta=meta)


def _listed(x) -> list:
    return [None if not np.isfinite(v) else float(v) for v in np.asarray(x, float)]


def _reduced_basis_check(rb, stored, peaks) -> dict:
    """The ROM against the reduced basis' response on its trial grid in 10–5000 Hz (the
    frequencies between the direct checks), per band: max |G_rom − G_rb| / peak (%) and the
    reduced basis' own estimated |ΔG| / peak (%), both per acceleration as the ROM measures,
    and the worst frequency of each band."""
    from fe_core.rom import band_errors_pct, band_max
    f, Y, E = rb.last_trial
    keep = (f >= 10.0) & (f <= 5000.0)
    f, Y, E = f[keep], Y[keep], E[keep]
    G_rb = per_acceleration_direct(Y, f)
    dG = np.abs(per_acceleration_direct(E, f))
    G_rom = fmu_transfer(stored, f)
    err = np.abs(G_rom - G_rb) / peaks * 100
    worst = []
    for _, lo, hi, _t in BANDS:
        inb = np.flatnonzero((f >= lo) & (f <= hi))
        worst.append(float(f[inb[np.argmax(err[inb].max(axis=(1, 2)))]]) if inb.size else None)
    return {"n_freqs": int(f.size), "error_pct": fmu_errors_pct(G_rom, G_rb, f, peaks),
            "rb_estimate_pct": band_max(band_errors_pct(f, dG, np.zeros_like(dG), peaks, BANDS)),
            "worst_hz": worst}


# ----------------------------------------------------------------------------------------------
# Co-simulation check
# ----------------------------------------------------------------------------------------------

def palm_block(config, link_direction=(0.0, 1.0, 0.0)):
    """``lumped.palm_arm_block`` of the config's palm/arm (the block the finger FMU couples to)."""
    from lumped.palm_arm import palm_arm_block
    return palm_arm_block(config.palm_arm, link_direction, name="palm_arm")


# ----------------------------------------------------------------------------------------------
# The assembled model in python-control
# ----------------------------------------------------------------------------------------------

def finger_statespace(rom, name: str = "finger"):
    """The stored ROM as a named ``control.StateSpace`` (inputs u, v, a of handle and MCP)."""
    import control as ct
    return ct.ss(rom.A, rom.B, rom.C, rom.D, inputs=list(rom.input_names),
                 outputs=list(rom.output_names), name=name)


def assembled_statespace(rom, config, shaker: bool = False, link_direction=None):
    """Finger ROM + palm/arm (``lumped.palm_arm_block``) (+ shaker) as one ``control.StateSpace``
    (``control.interconnect``, signals connected by name):

        handle kinematics (∫∫ handle_acc)  ─handle_disp/vel/acc─▶ finger ROM, palm/arm
        palm/arm ─palm_disp/vel/acc─▶ finger ROM (mcp_disp/vel/acc);  finger ─mcp_force─▶ palm

    Inputs ``handle_acc_x/y/z`` (m/s²); outputs the segment accelerations, ``grip_force_dyn_N``,
    ``mcp_force_*`` and ``palm_acc_*``. The channel handle_acc_i → distal_acc_j is the
    transmissibility T_ji(ω). With ``shaker=True`` the handle is carried by
    ``lumped.triaxial_shaker_block`` loaded by the palm's force on the handle (the finger's own
    reaction on the handle is not fed back: the ROM does not output it): inputs
    ``shaker_voltage_*``, extra outputs ``handle_acc_*``.

    ``link_direction`` of the palm's handle links: by default that of the FE model the ROM
    came from (handle axis → MCP, ``rom.meta['palm_point_m']``), else +y.
    """
    import control as ct
    from lumped.interconnect import handle_kinematics_block
    from lumped.palm_arm import names
    finger = finger_statespace(rom, "finger")
    if link_direction is None:
        from lumped.palm_arm import link_direction_from_point
        point = (rom.meta or {}).get("palm_point_m")
        link_direction = (0.0, 1.0, 0.0) if point is None else link_direction_from_point(point)
    palm = palm_block(config, link_direction)
    conns = ([[f"finger.mcp_disp_{a}", f"palm_arm.palm_disp_{a}"] for a in AXES]
             + [[f"finger.mcp_vel_{a}", f"palm_arm.palm_vel_{a}"] for a in AXES]
             + [[f"finger.mcp_acc_{a}", f"palm_arm.palm_acc_{a}"] for a in AXES]
             + [[f"palm_arm.mcp_force_{a}", f"finger.mcp_force_{a}"] for a in AXES])
    if shaker:
        from lumped.shaker import triaxial_shaker_block
        src = triaxial_shaker_block(name="shaker")
        conns += [[f"shaker.handle_ext_force_{a}", f"palm_arm.palm_force_on_handle_{a}"] for a in AXES]
        inputs = names("shaker_voltage")
        inplist = [f"shaker.shaker_voltage_{a}" for a in AXES]
    else:
        src = handle_kinematics_block(name="shaker")
        inputs = names("handle_acc")
        inplist = [f"shaker.handle_acc_in_{a}" for a in AXES]
    for q in ("disp", "vel", "acc"):
        conns += [[f"finger.handle_{q}_{a}", f"shaker.handle_{q}_{a}"] for a in AXES]
    for q in ("disp", "vel"):
        conns += [[f"palm_arm.handle_{q}_{a}", f"shaker.handle_{q}_{a}"] for a in AXES]
    outputs = list(OUTPUTS) + names("palm_acc") + (names("handle_acc") if shaker else [])
    outlist = ([f"finger.{o}" for o in OUTPUTS] + [f"palm_arm.palm_acc_{a}" for a in AXES]
               + ([f"shaker.handle_acc_{a}" for a in AXES] if shaker else []))
    sys = ct.interconnect([finger, palm, src], connections=conns, inplist=inplist,
                          outlist=outlist, inputs=inputs, outputs=outputs, check_unused=False,
                          name="finger_palm_assembly")
    return ct.ss(sys.A, sys.B, sys.C, sys.D, inputs=inputs, outputs=outputs,
                 name="finger_palm_assembly")


def assembled_error_pct_of_peak(sys, direct) -> np.ndarray:
    """|G − Y| in % of peak, (n_freq, 9, 3), each output's peak over the handle vector (the
    ROM's measure, ``INPUT_GROUPS``): the assembled system's
    handle_acc → segment-acceleration channels (``transmissibility_channels``) against a
    direct monolithic solve ``direct`` (``fe_core.harmonic.FrequencyResponse``, its first 9
    outputs the segment motions). Each peak is the larger of the two models' on a dense
    10–5000 Hz grid and the solved frequencies."""
    from fe_core.rom import curve_peaks
    G = transmissibility_channels(sys, direct.freqs_Hz)
    Y = direct.Y[:, :9, :]
    dense = transmissibility_channels(sys, np.geomspace(10, 5000, 300))
    hand = (INPUT_GROUPS[0],)   # the ROM's error measure: per output and handle vector
    return np.abs(G - Y) / np.maximum(curve_peaks(dense, hand), curve_peaks(Y, hand)) * 100


def transmissibility_channels(sys, f_hz) -> np.ndarray:
    """(K, 9, 3) complex: segment acceleration outputs per handle acceleration input of an
    :func:`assembled_statespace` (prescribed handle) at ``f_hz``."""
    iout = [sys.output_labels.index(o) for o in MOTION_OUTPUTS]
    iin = [sys.input_labels.index(f"handle_acc_{a}") for a in AXES]
    f = np.atleast_1d(np.asarray(f_hz, float))
    G = sys(2j * np.pi * f)
    G = G[np.ix_(iout, iin)] if G.ndim == 2 else G[iout][:, iin]
    return np.moveaxis(G.reshape(len(iout), len(iin), f.size), -1, 0)


def channel_responses(sys, f_hz, channels: Sequence[tuple[str, str]]) -> np.ndarray:
    """Complex frequency response (n_freq, n_channels) of ``(input, output)`` channels of a
    state-space ``sys``, from one eigendecomposition A = V Λ V⁻¹:
    G(s) = C V (s − Λ)⁻¹ V⁻¹ B + D, O(n) per frequency and channel. python-control's own
    evaluation solves an n×n system per frequency and channel: ~12 s for the default
    preset's three Bode channels (~450 states, 400 frequencies), which made a rerun into a
    new output directory exceed 10 s. The decomposition is checked against a direct solve at
    three frequencies and not used when V is too ill-conditioned to reproduce it (1e-8)."""
    f = np.atleast_1d(np.asarray(f_hz, float))
    iin = [sys.input_labels.index(i) for i, _ in channels]
    iout = [sys.output_labels.index(o) for _, o in channels]
    A, B, C, D = (np.asarray(m) for m in (sys.A, sys.B, sys.C, sys.D))
    s_ = 2j * np.pi * f
    lam, V = np.linalg.eig(A)
    try:
        Bv = np.linalg.solve(V, B[:, iin])
        Cv = C[iout] @ V
        G = np.einsum("ck,fk,kc->fc", Cv, 1.0 / (s_[:, None] - lam[None, :]), Bv)
        G += D[iout, iin][None, :]
        n = A.shape[0]
        for k in (0, f.size // 2, f.size - 1):   # spot check against the direct solve
            X = np.linalg.solve(s_[k] * np.eye(n) - A, B[:, iin])
            ref = np.einsum("ck,kc->c", C[iout], X) + D[iout, iin]
            if np.max(np.abs(G[k] - ref)) > 1e-8 * max(np.max(np.abs(ref)), 1e-300):
                raise np.linalg.LinAlgError("ill-conditioned eigenvectors")
        return G
    except np.linalg.LinAlgError:
        return np.stack([np.array([sys[o, i](sk) for sk in s_]).ravel()
                         for i, o in zip(iin, iout)], axis=1)


