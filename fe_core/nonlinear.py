"""Newton–Raphson with load stepping, automatic cutback and an element-inversion guard.

Generic over a *problem* object (the static grip preload, the test blocks, ...;
``fe_core.static_problem.StaticProblem`` is a ready-made one)::

    problem.residual(u, load_factor) -> R (n,)          out-of-balance force, R = f_int − f_ext (N)
    problem.tangent(u, load_factor)  -> K (n, n) sparse  ∂R/∂u (N/m)

optional, used when present::

    problem.residual_and_tangent(u, lf) -> (R, K)   one pass over the elements instead of two
    problem.get_history() / set_history(h)          path-dependent state (contact stick points,
                                                    AL multipliers); restored on every cutback
    problem.augment(u, lf) -> bool                  after a converged solve: update AL
                                                    multipliers, True if another pass is needed
    problem.commit(u, lf)                           accept the step (update friction history)
    problem.force_scale(u, lf) -> float             a force norm (N) for the relative test, e.g.
                                                    |f_int| including reactions; without it the
                                                    first |R| of the solve (after the predictor
                                                    that can be tiny, so provide it)

Convergence of a Newton solve (both required)::

    |R_k| ≤ max(rtol · scale, atol)                 residual force norm (N)
    |Δu_k · R_k| ≤ energy_rtol · |Δu_0 · R_0|       energy norm of the last correction (J)

A solve fails on: an ``ElementInversionError`` (det F ≤ 0, raised by the problem), a non-finite
or exploding residual, a singular tangent, or ``max_iter`` iterations. A failed step is retried
from the last converged state with the load increment × ``cut``; increments grow by ``grow``
after easy steps. Below ``min_step`` the solver raises ``PreloadDivergedError`` carrying the
whole step/iteration history and the last converged state.

The load factor is whatever the problem maps to its loading (displacement, force, moment; a
geometric force ramp is a problem-side mapping of a linear load factor).
"""
from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .hyperelastic import ElementInversionError

__all__ = ["NewtonOptions", "ConvergedState", "SolveResult", "PreloadDivergedError",
           "StepFailure", "newton_solve", "solve_load_path", "spsolve_checked"]

log = logging.getLogger(__name__)

#: newton_solve assembles the tangent only where it solves for a correction (see there);
#: False restores the eager tangent at every evaluation, for bench/bench_newton_profile.py's
#: before/after comparison only (the iterates are the same either way)
LAZY_TANGENT = True


@dataclass(frozen=True)
class NewtonOptions:
    rtol: float = 1e-9            # residual norm relative to the force scale
    atol: float = 1e-10           # absolute residual floor (N): above the round-off of K/μ ~ 1e5
    energy_rtol: float = 1e-16    # |Δu·R| relative to the first iteration's
    max_iter: int = 25
    divergence_factor: float = 1e6  # |R| above this × scale → fail now instead of max_iter
    initial_step: float = 0.25    # load-factor increment of the first step
    min_step: float = 1e-4
    max_step: float = 1.0
    grow: float = 1.5
    cut: float = 0.5
    easy_iterations: int = 6      # grow the increment after a step converging this fast
    max_al_passes: int = 20
    max_backtracks: int = 4       # halvings of a Newton correction that inverts elements
    tangent_predictor: bool = True  # start each step from the linearised (Euler) predictor
    secant_predictor: bool = False  # start from the extrapolation of the last two accepted
                                    # states (first step: tangent predictor if enabled)
    # Stagnation acceptance (None: off). Frictional contact with a C¹ onset and regularised
    # stick/slip is not C²: near a switching node Newton converges to ~1e-5 of the force
    # scale and then cycles. If the best residual seen is ≤ stagnation_rtol × the problem's
    # force_scale (the first residual if it has none) and has
    # not improved for stagnation_iterations iterations (or max_iter is reached), that best
    # iterate is accepted (status 'stagnated' in the record, its residual kept).
    stagnation_rtol: float | None = None
    stagnation_iterations: int = 6
    # A new best |R| counts as progress (for stagnation and for line_search_after) only if it is
    # this fraction below the previous best; the accepted iterate is still the lowest. Why:
    # tiny line-search steps at the residual floor lower |R| in its 4th digit and would never
    # count as stagnating before max_iter (``bench/bench_preload.py --preset default``).
    stagnation_progress: float = 1e-3
    # Residual line search (off: full Newton steps, halved only on element inversion). On:
    # a correction that does not decrease |R| by the Armijo factor (1 − 1e-4 α) is shortened
    # to the minimiser of the quadratic through |R(0)|², its slope −2|R(0)|² (exact for the
    # Newton direction of an exact tangent) and |R(α)|², clipped to [0.1 α, 0.5 α], at most
    # ``line_search_backtracks`` times (residuals only; the tangent once at the accepted α);
    # if none decreases |R| the trial with the smallest |R| is taken. Why: a lightly loaded
    # finger whose pad slides has a near-singular tangent (slipping nodes carry no tangential
    # stiffness), the Newton step swings the distal phalanx across the 20 µm friction
    # regularisation and full steps cycle (``bench/bench_preload.py --preset default``, grips
    # below 2 N).
    # ``line_search_after``: the line search starts once the best |R| of the solve has not
    # improved for this many iterations (0: from the first iteration), and stays on. Why not
    # always: Newton through a contact change is often non-monotone (a new best every second
    # iterate) and still converges, and Armijo from the start damps it to α = 0.1 for many
    # iterations; a cycle makes no new best, so waiting for one catches only the cycle.
    line_search: bool = False
    line_search_after: int = 0
    line_search_backtracks: int = 4
    # Displacement-correction acceptance (None: off). A step is also converged when |R| is
    # within max(rtol × force_scale, atol) at two successive iterates and the correction just
    # applied moved no node by more than this (m; ``problem.correction_size``), in place of
    # the energy test. Why: a near-singular local mode (a soft-tissue node with a negative
    # load-controlled tangent eigenvalue, ``bench/diagnose_preload_modes.py``) is driven by the
    # round-off floor of R, so |Δu·R| never falls and the corrections grow until elements
    # invert, although |R| is already within tolerance. The force test still holds wherever
    # the stiffness resolves position: 10 µm on a contact node would leave ~0.02 N of residual.
    correction_atol: float | None = None


@dataclass(frozen=True)
class ConvergedState:
    """Last accepted equilibrium: displacement (m), load factor, and the problem's history."""
    u: np.ndarray
    load_factor: float
    problem_history: Any = None


@dataclass(frozen=True)
class SolveResult:
    u: np.ndarray
    load_factor: float
    history: list
    n_steps: int
    n_cutbacks: int


class PreloadDivergedError(RuntimeError):
    """The load path could not be followed even with the smallest allowed increment.

    ``history``: list of per-solve records (dicts with step, load_factor, increment, pass,
    iterations, residual_norms, energy_norms, status, reason); ``last_converged_state``: a
    ConvergedState to restart from or to inspect.
    """

    def __init__(self, message: str, history: list, last_converged_state: ConvergedState):
        super().__init__(message)
        self.message = message
        self.history = history
        self.last_converged_state = last_converged_state


class StepFailure(RuntimeError):
    """One Newton solve failed (internal: triggers a cutback)."""

    def __init__(self, reason: str, record: dict):
        super().__init__(reason)
        self.reason = reason
        self.record = record


def spsolve_checked(K: sp.spmatrix, b: np.ndarray) -> np.ndarray:
    """Sparse direct solve (SuperLU) that reports singular or non-finite results as errors."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", spla.MatrixRankWarning)
        try:
            x = spla.splu(sp.csc_matrix(K)).solve(b)
        except (RuntimeError, spla.MatrixRankWarning) as exc:
            raise np.linalg.LinAlgError(f"singular tangent: {exc}") from exc
    if not np.all(np.isfinite(x)):
        raise np.linalg.LinAlgError("non-finite Newton correction")
    return x


def _eval(problem, u, lf, need_tangent=True):
    if need_tangent and hasattr(problem, "residual_and_tangent"):
        return problem.residual_and_tangent(u, lf)
    R = problem.residual(u, lf)
    return R, (problem.tangent(u, lf) if need_tangent else None)


def _tangent(problem, u, lf):
    """The tangent at u: one residual_and_tangent pass if the problem has it (its residual
    is the one already evaluated there, recomputed), else ``problem.tangent`` alone."""
    if hasattr(problem, "residual_and_tangent"):
        return problem.residual_and_tangent(u, lf)[1]
    return problem.tangent(u, lf)


def newton_solve(problem, u0: np.ndarray, load_factor: float, opts: NewtonOptions = NewtonOptions(),
                 linear_solver: Callable = spsolve_checked, record: dict | None = None
                 ) -> tuple[np.ndarray, dict]:
    """Equilibrium R(u, load_factor) = 0 by full Newton from u0. Returns (u, record).

    Raises StepFailure (with the partial record) when the solve fails.
    """
    rec = record if record is not None else {}
    rec.setdefault("residual_norms", [])
    rec.setdefault("energy_norms", [])
    u = np.array(u0, dtype=float)
    e0 = None
    e_last = None
    c_last = None                      # largest nodal move of the last correction (m)
    within_prev = False                # the previous iterate met the force test
    ref = None
    # The tangent is assembled only where a Newton correction is solved for (K None until
    # then): an iterate that converges, or a trial point the line search or the inversion
    # guard rejects, needs its residual only. Why: those were ~40 % of all tangents of a ramp
    # (bench/bench_newton_profile.py); the iterates are the same bit for bit.
    try:
        scale = (float(problem.force_scale(u, load_factor)) if hasattr(problem, "force_scale")
                 else 0.0)
        R, K = _eval(problem, u, load_factor, need_tangent=not LAZY_TANGENT)
    except ElementInversionError as exc:
        rec["iterations"] = 0
        raise StepFailure(f"element inversion at the step start: {exc}", rec) from exc
    rec.setdefault("line_search", [])
    best = (np.inf, None, -1)          # (|R|, u, iteration) for stagnation acceptance
    searching = False                  # the residual line search is on (NewtonOptions)

    def stagnated(it, final):
        if opts.stagnation_rtol is None or best[1] is None:
            return False
        # relative to the problem's force scale, not to the first residual: a predictor's
        # residual can be 10³× the forces at a small load and would accept a wrong state
        ok = best[0] <= max(opts.stagnation_rtol * (scale if scale > 0 else ref), opts.atol)
        return ok and (final or it - best[2] >= opts.stagnation_iterations)

    for it in range(opts.max_iter + 1):
        rn = float(np.linalg.norm(R))
        rec["residual_norms"].append(rn)
        if rn < best[0]:   # the lowest iterate, and when |R| last made real progress
            best = (rn, u, it if rn < (1.0 - opts.stagnation_progress) * best[0] else best[2])
        log.debug("λ %.6g it %d |R| %.3e |ΔuR| %s α %s", load_factor, it, rn,
                  "-" if e_last is None else f"{e_last:.3e}",
                  rec["line_search"][-1] if rec.get("line_search") else "-")
        if not np.isfinite(rn):
            rec["iterations"] = it
            raise StepFailure("non-finite residual", rec)
        if ref is None:
            ref = max(rn, scale)
        tol = max(opts.rtol * ref, opts.atol)
        if rn <= opts.atol or (rn <= tol and e_last is not None
                               and e_last <= opts.energy_rtol * e0):
            rec["iterations"] = it
            rec["force_tolerance"] = tol     # rtol × max(first |R| of the step, force scale)
            return u, rec
        # the energy test gets one iterate within the force tolerance first: where the tangent
        # resolves every mode it passes there, and the state is the one it always accepted.
        # The force tolerance here is relative to the problem's force scale, not to the step's
        # first residual (a predictor's residual can be far above the forces)
        tol_c = max(opts.rtol * scale, opts.atol) if scale > 0 else tol
        if (rn <= tol_c and within_prev and c_last is not None
                and opts.correction_atol is not None and c_last <= opts.correction_atol):
            rec["iterations"] = it
            rec["converged_on"] = "correction"
            rec["force_tolerance"] = tol_c
            return u, rec
        within_prev = rn <= tol_c
        if rn > opts.divergence_factor * ref:
            rec["iterations"] = it
            raise StepFailure(f"residual exploded to {rn:.3g} (scale {ref:.3g})", rec)
        if stagnated(it, it == opts.max_iter):
            rec["iterations"] = it
            rec["stagnated_residual"] = best[0]
            log.debug("λ %.6g: accepted the best iterate (|R| %.3e, iteration %d) after "
                      "stagnation", load_factor, best[0], best[2])
            return best[1], rec
        if it == opts.max_iter:
            break
        try:
            if K is None:      # the same evaluation as the residual's, now with the tangent
                K = _tangent(problem, u, load_factor)
            du = linear_solver(K, -R)
        except np.linalg.LinAlgError as exc:
            rec["iterations"] = it
            raise StepFailure(str(exc), rec) from exc
        e_last = abs(float(du @ R))
        rec["energy_norms"].append(e_last)
        if e0 is None:
            e0 = max(e_last, np.finfo(float).tiny)
        # inversion guard inside the iteration: halve the correction while it inverts elements
        # (a full step of a nearly incompressible body onto a stiff penalty often overshoots)
        alpha = 1.0
        for _ in range(opts.max_backtracks + 1):
            try:
                R_new, K_new = _eval(problem, u + alpha * du, load_factor,
                                     need_tangent=not LAZY_TANGENT)
                break
            except ElementInversionError as exc:
                last_exc = exc
                alpha *= 0.5
        else:
            rec["iterations"] = it + 1
            raise StepFailure(f"element inversion: {last_exc}", rec) from last_exc
        searching = searching or (opts.line_search
                                  and it - best[2] >= opts.line_search_after)
        if searching:
            alpha, R_new, K_new = _residual_line_search(problem, u, du, load_factor, rn, alpha,
                                                        R_new, K_new, opts)
        R, K = R_new, K_new
        rec["line_search"].append(alpha)
        u = u + alpha * du
        if opts.correction_atol is not None:
            c_last = alpha * float(problem.correction_size(du))
    rec["iterations"] = opts.max_iter
    raise StepFailure(f"no convergence in {opts.max_iter} iterations "
                      f"(|R| = {rec['residual_norms'][-1]:.3g}, tol {tol:.3g})", rec)


def _residual_line_search(problem, u, du, load_factor, r0, alpha, R_a, K_a, opts):
    """Backtracking on φ(α) = |R(u + α du)|² (``NewtonOptions.line_search``), starting from
    the trial α whose residual and tangent (R_a, K_a) are given. Returns (α, R, K) at the
    accepted α (K None: newton_solve assembles the tangent there when it needs it)."""
    phi0 = r0 * r0
    trials = [(float(np.linalg.norm(R_a)), alpha, R_a, K_a)]
    for _ in range(opts.line_search_backtracks):
        ra, a, _, _ = trials[-1]
        if ra <= (1.0 - 1e-4 * a) * r0:
            break
        # minimiser of the quadratic through φ(0), φ'(0) = −2 φ(0) and φ(a)
        denom = ra * ra - phi0 + 2.0 * phi0 * a
        a_new = phi0 * a * a / denom if denom > 0 else 0.5 * a
        a_new = float(np.clip(a_new, 0.1 * a, 0.5 * a))
        try:
            R_t = problem.residual(u + a_new * du, load_factor)
        except ElementInversionError:
            trials.append((np.inf, a_new, None, None))
            continue
        trials.append((float(np.linalg.norm(R_t)), a_new, R_t, None))
    k = len(trials) - 1
    if not trials[k][0] <= (1.0 - 1e-4 * trials[k][1]) * r0:   # none decreased |R|: the best
        k = min(range(len(trials)), key=lambda i: trials[i][0])
    _, a, R_a, K_a = trials[k]
    # re-evaluated unless it was the last evaluation: the problem keeps per-evaluation state
    # (the contact state of the iterate) that must be the accepted one's; the tangent is left
    # to newton_solve, which assembles it when it solves for the next correction
    if k != len(trials) - 1 or (K_a is None and not LAZY_TANGENT):
        R_a, K_a = _eval(problem, u + a * du, load_factor, need_tangent=not LAZY_TANGENT)
    return a, R_a, K_a


def tangent_predictor(problem, u: np.ndarray, lf_old: float, lf_new: float,
                      linear_solver: Callable = spsolve_checked,
                      opts: NewtonOptions = NewtonOptions()) -> np.ndarray:
    """Euler predictor u + Δu with K(u, λ_old) Δu = −[R(u, λ_old) + ∂R/∂λ Δλ].

    Why: evaluating the tangent at the *unbalanced* state u(λ_old) with the new prescribed
    displacements (the naive start) distorts the elements next to the moved boundary; with
    K/μ ~ 10⁵ their pressure makes the geometric stiffness indefinite and Newton wanders off.
    The predictor linearises about the converged state instead; ∂R/∂λ comes from a one-sided
    difference of the residual (exact for loads and prescribed values linear in λ). If the
    predictor inverts elements it is halved (up to ``max_backtracks`` times), else dropped.
    """
    dl = lf_new - lf_old
    s = 1e-6 * dl
    try:
        R0, K = _eval(problem, u, lf_old)
        R1 = problem.residual(u, lf_old + s)
        du = linear_solver(K, -(R0 + (R1 - R0) * (dl / s)))
    except (ElementInversionError, np.linalg.LinAlgError):
        return u
    alpha = 1.0
    for _ in range(opts.max_backtracks + 1):
        try:
            problem.residual(u + alpha * du, lf_new)
            return u + alpha * du
        except ElementInversionError:
            alpha *= 0.5
    return u


def secant_predictor(problem, prev: ConvergedState, last: ConvergedState,
                     lf_new: float) -> np.ndarray:
    """u_n + (u_n − u_{n−1}) (λ_new − λ_n)/(λ_n − λ_{n−1}): the path's secant, or u_n if that
    inverts an element. Why: on the finger's contact the Euler predictor (tangent at u_n,
    contact set frozen) left residuals of 50–250 N against a 4 N grip; the secant carries the
    contact set's change along."""
    dl = last.load_factor - prev.load_factor
    if dl == 0:
        return last.u
    u = last.u + (last.u - prev.u) * ((lf_new - last.load_factor) / dl)
    try:
        problem.residual(u, lf_new)
    except ElementInversionError:
        return last.u
    return u


def solve_load_path(problem, u0: np.ndarray, load_factor_start: float = 0.0,
                    load_factor_end: float = 1.0, opts: NewtonOptions = NewtonOptions(),
                    stations: Sequence[float] = (), linear_solver: Callable = spsolve_checked,
                    on_step: Callable[[ConvergedState], None] | None = None) -> SolveResult:
    """Follow the load factor from start to end with adaptive increments and cutbacks.

    ``stations``: load factors that must be hit exactly (e.g. the grip levels 15, 30, 50 N);
    ``on_step`` is called with every accepted state (e.g. to store intermediate preloads); if
    it returns True the path ends there (the result holds that state and the full history).
    """
    get_h = getattr(problem, "get_history", lambda: None)
    set_h = getattr(problem, "set_history", lambda h: None)
    augment = getattr(problem, "augment", None)
    commit = getattr(problem, "commit", None)

    lf = float(load_factor_start)
    end = float(load_factor_end)
    direction = 1.0 if end >= lf else -1.0
    targets = sorted({float(s) for s in stations if direction * (s - lf) > 0
                      and direction * (end - s) > 0} | {end}, key=lambda s: direction * s)
    last = ConvergedState(np.array(u0, dtype=float), lf, get_h())
    prev: ConvergedState | None = None
    history: list = []
    dl = min(opts.initial_step, opts.max_step) * abs(end - lf) if end != lf else 0.0
    dl_min = opts.min_step * max(abs(end - lf), 1e-300)
    dl_max = opts.max_step * abs(end - lf)
    step = 0
    cutbacks = 0
    for target in targets:
        while direction * (target - last.load_factor) > 1e-14 * max(1.0, abs(target)):
            step += 1
            lf_new = last.load_factor + direction * dl
            if direction * (lf_new - target) > 0:
                lf_new = target
            rec = {"step": step, "load_factor": lf_new,
                   "increment": lf_new - last.load_factor}
            try:
                u = last.u
                if opts.secant_predictor and prev is not None:
                    u = secant_predictor(problem, prev, last, lf_new)
                elif opts.tangent_predictor:
                    u = tangent_predictor(problem, last.u, last.load_factor, lf_new,
                                          linear_solver, opts)
                n_it = 0
                for p in range(opts.max_al_passes):
                    rec_p = dict(rec, **{"pass": p})
                    u, rec_p = newton_solve(problem, u, lf_new, opts, linear_solver, rec_p)
                    rec_p["status"] = "converged"
                    history.append(rec_p)
                    n_it += rec_p["iterations"]
                    if augment is None or not augment(u, lf_new):
                        break
                else:
                    raise StepFailure(f"augmented Lagrangian not converged in "
                                      f"{opts.max_al_passes} passes", dict(rec))
            except StepFailure as fail:
                fail.record.update(status="cutback", reason=fail.reason)
                history.append(fail.record)
                set_h(last.problem_history)
                cutbacks += 1
                # the reason is what a user watching a slow ramp needs (inversion, contact
                # set, no convergence), so it is on the progress stream, not only in history
                log.info("cutback at load factor %.6g: %s", lf_new, fail.reason)
                dl *= opts.cut
                if dl < dl_min:
                    raise PreloadDivergedError(
                        f"load path diverged at load factor {lf_new:.6g} (last converged "
                        f"{last.load_factor:.6g}, increment {dl / opts.cut:.3g} < min "
                        f"{dl_min:.3g}): {fail.reason}", history, last) from None
                continue
            if commit is not None:
                commit(u, lf_new)
            prev, last = last, ConvergedState(u, lf_new, get_h())
            if on_step is not None and on_step(last):   # the caller asks to stop here
                return SolveResult(last.u, last.load_factor, history, step, cutbacks)
            if n_it <= opts.easy_iterations:
                dl = min(dl * opts.grow, dl_max)
    return SolveResult(last.u, last.load_factor, history, step, cutbacks)
