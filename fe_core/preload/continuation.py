"""Re-solving a preload by continuation from a stored state (changed parameters, same mesh).

A calibration or design study asks for the grip at parameters near those of a state already
computed (soft-tissue constants, moment ratio, covering). A fresh ramp from the undeformed
pose repeats the whole flexion path (25 steps, ~180 Newton iterations on the coarse preset to
15 N); continuation instead

1. moves the parameters from the stored state's to the requested ones along a homotopy
   λ ∈ [0, 1] (``setup_at(λ)`` builds the problem at the interpolated parameters), each
   increment solved by Newton at the stored state's mean flexion ψ from the previous
   increment's state and friction history (an increment that does not converge is halved);
2. root-searches the grip on ψ in the new parameters (``preload_to_grips``' regula falsi),
   first loading or unloading from the continued state until the target is bracketed.

The friction history is carried along, so the continued state has its own loading path, not
a fresh ramp's: how far apart the two are is measured, not assumed
(``tests/fe_core/test_preload_continuation.py``, ``bench/bench_preload_continuation.py``).
"""
from __future__ import annotations

import logging
import time
from typing import Callable

import numpy as np

from ..contact import ContactHistory
from .params import GripNotReachedError, GripPreloadError, check_grip_target
from .problem import PreloadSetup
from .ramp import _Record, _refine, _Runner
from .state import PreloadState

log = logging.getLogger(__name__)


def _record_from_state(setup: PreloadSetup, state: PreloadState) -> _Record:
    """The stored state as a converged record of ``setup`` (its ψ under setup's moment ratio)."""
    q = np.asarray(state.q, dtype=float)
    if q.shape != (setup.T.shape[1],):
        raise ValueError(f"the stored state has {q.size} unknowns, the setup "
                         f"{setup.T.shape[1]}: continuation needs the same mesh and joints")
    hist = ContactHistory(np.array(state.contact_multipliers_N, dtype=float),
                          np.array(state.contact_stick_points_m, dtype=float))
    s = float(state.moment_scale_Nm)
    return _carry(setup, _Record(0.0, s, 0.0, np.concatenate([q, [s]]), hist, None))


def _carry(setup: PreloadSetup, rec: _Record) -> _Record:
    """``rec`` (converged in another setup) as a start record of ``setup``."""
    prob = setup.problem
    prob.set_history(rec.history)
    m = np.asarray(prob.moment_vector, dtype=float)
    q = rec.z[:-1]
    cstate = prob.contact_state(q, 1.0)
    fN = (cstate.normal_force[:, None] * cstate.normal).sum(axis=0)
    return _Record(float(m @ q / m.sum()), rec.s, float(np.linalg.norm(fN)),
                   np.array(rec.z), rec.history, cstate)


def continue_preload(setup_at: Callable[[float], PreloadSetup], state: PreloadState,
                     grip_N: float, increments: int = 2, max_halvings: int = 4,
                     grip_range=(0.0, float("inf"))) -> PreloadState:
    """The grip ``grip_N`` at the parameters of ``setup_at(1.0)``, continued from ``state``
    (an equilibrium of ``setup_at(0.0)``'s parameters on the same mesh). See the module
    docstring. ``increments``: the homotopy's first subdivision of λ.

    Raises GripPreloadError if an increment does not converge after ``max_halvings`` halvings,
    GripNotReachedError if the grip cannot be bracketed within ``max_flexion_rad``.
    """
    target = check_grip_target(grip_N, grip_range)
    t0 = time.perf_counter()
    stats = {"iterations": 0, "steps": 0, "cutbacks": 0}
    history: list = []
    setup = setup_at(0.0)
    rec = _record_from_state(setup, state)
    lam, dlam, halvings = 0.0, 1.0 / max(1, increments), 0
    while lam < 1.0 - 1e-12:
        nxt = min(1.0, lam + dlam)
        trial_setup = setup_at(nxt)
        run = _Runner(trial_setup)
        start = _carry(trial_setup, rec)
        try:
            new = run.advance(start, start.psi, keep=False)
        except GripPreloadError as exc:
            _add(stats, history, run)
            halvings += 1
            if halvings > max_halvings:
                raise GripPreloadError(
                    f"continuation did not converge from λ {lam:.4g} to {nxt:.4g} after "
                    f"{max_halvings} halvings: {exc}", history, exc.last_converged_state,
                    exc.last_preload_state) from exc
            dlam *= 0.5
            stats["cutbacks"] += 1
            continue
        _add(stats, history, run)
        log.info("continuation λ %.3f: grip %.3f N at ψ %.4f rad", nxt, new.grip, new.psi)
        rec, lam, setup = new, nxt, trial_setup
    # the grip in the new parameters: bracket the target from the continued state, then refine
    run = _Runner(setup)
    rec = _carry(setup, rec)
    tol = setup.params.grip_rtol
    records = [rec]

    def fail(msg, best):
        raise GripNotReachedError(msg, history + list(run.history), None, run._state(best))

    if abs(rec.grip / target - 1.0) > tol:
        if rec.grip < target:
            records.append(run.advance(rec, setup.params.max_flexion_rad,
                                       stop_above=target * (1 + tol)))
            records.extend(run.records)
            if max(r.grip for r in records) < target * (1 - tol):
                fail(f"continuation: grip {target:g} N not reached (at most "
                     f"{max(r.grip for r in records):.4g} N)", records[-1])
        else:       # unload in ψ (proportional to the grip, a little beyond) to bracket it
            psi_lo = rec.psi * (target / rec.grip) ** 0.7 * 0.97
            low = run.advance(rec, psi_lo, keep=False)
            records.insert(0, low)
            if low.grip > target:
                fail(f"continuation: unloading to ψ {psi_lo:.4g} rad left the grip at "
                     f"{low.grip:.4g} N, above {target:g} N", low)
        best = _refine(run, sorted(records, key=lambda r: r.psi), target, tol, fail)
    else:
        best = rec
    _add(stats, history, run)
    stats["wall"] = time.perf_counter() - t0
    run.stats, run.history, run.t0 = stats, history, t0
    return run._state(best)


def _add(stats: dict, history: list, run: _Runner) -> None:
    for k in ("iterations", "steps", "cutbacks"):
        stats[k] += run.stats[k]
    history.extend(run.history)
    run.stats = {"iterations": 0, "steps": 0, "cutbacks": 0}
    run.history = []
