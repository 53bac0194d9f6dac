"""The flexion ramp and the root search on the grip (``preload_to_grips``).

Root search
-----------
``preload_to_grips`` raises ψ until the grip passes each target and refines by Illinois regula
falsi on G(ψ), restarting from the ramp's converged state just below the target (a monotone
loading path for the friction history) until |G / G_target − 1| ≤ 0.5 %. One ramp serves all
levels.

Torque about the handle axis (a property of the model, measured)
---------------------------------------------------------------
The MCP moment acts between the proximal phalanx and the palm mass M, which has translational
DOFs only: it is an external torque on the finger. Normal contact forces point through the
handle axis and the two K_L links run to it, so about that axis only friction (≤ μ R Σ t_N, R
the covered radius) and the soft ground springs (997 N/m) can react M_mcp. A moment ratio whose
MCP share exceeds what friction can carry makes the hand roll round the handle instead of
squeezing it (see ``moment_ratio`` in ``fingervib/default.toml``).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from ..contact import OPEN, ContactHistory
from ..nonlinear import ConvergedState, PreloadDivergedError, solve_load_path
from ..static_problem import CylinderContact
from .linear_solver import make_linear_solver
from .params import GRIP_RANGE_N, GripNotReachedError, GripPreloadError, check_grip_target
from .problem import FlexionControl, PreloadSetup
from .state import PreloadState, _make_state

log = logging.getLogger(__name__)


@dataclass
class _Record:
    psi: float                # controlled mean flexion (rad)
    s: float                  # moment scale (N·m)
    grip: float               # |Σ t_N n| (N)
    z: np.ndarray             # [q; s]
    history: ContactHistory
    cstate: object

    @property
    def q(self):
        return self.z[:-1]



class _Runner:
    """Follows the flexion-controlled path, keeping every converged state and all statistics."""

    def __init__(self, setup: PreloadSetup):
        self.setup = setup
        # condense only P1disc's four pressures per element: it makes P1disc's Newton iterations
        # 2.5× cheaper, while P2–P0's one pressure saves less per iteration than the extra
        # iterations it then needs (test mesh to ψ 0.02 rad: 108 vs 101 s; bench/bench_preload.py)
        blocks = setup.pressure_blocks
        self.solver = make_linear_solver(
            setup.params.backend, blocks if blocks is not None and blocks.shape[1] > 1 else None)
        self.control = FlexionControl(setup.problem)
        self.records: list[_Record] = []
        self.history: list = []
        self.stats = {"iterations": 0, "steps": 0, "cutbacks": 0}
        self.t0 = time.perf_counter()
        self.peak: _Record | None = None     # largest grip of the ramp so far
        self.recent: list[_Record] = []      # the last accepted steps (stall test)
        self.limit: str | None = None        # why the ramp ended below its target
        prob = setup.problem
        prob.contact.history = _initial_history(prob.contact)
        n_q = setup.T.shape[1]
        self.origin = _Record(0.0, 0.0, 0.0, np.zeros(n_q + 1), prob.contact.history,
                              prob.contact_state(np.zeros(n_q), 0.0))

    def _state(self, rec: _Record) -> PreloadState:
        self.stats["wall"] = time.perf_counter() - self.t0
        return _make_state(self.setup, rec.q, rec.s, rec.cstate, rec.history, self.stats,
                           self.history)

    def advance(self, start: _Record, psi_to: float, stop_above: float | None = None,
                keep: bool = True) -> _Record:
        """Solve from the converged ``start`` to mean flexion ψ = psi_to (rad); every converged
        step is recorded (``keep``). With ``stop_above`` the ramp ends at the first step whose
        grip exceeds it. Returns the last record."""
        prob, ctl, p = self.setup.problem, self.control, self.setup.params
        ctl.psi_path = (start.psi, float(psi_to))
        prob.set_history(start.history)
        span = abs(psi_to - start.psi)
        if span > 0:
            opts = replace(p.newton, initial_step=min(1.0, p.flexion_step_rad / span),
                           max_step=min(1.0, p.max_flexion_step_rad / span),
                           min_step=min(p.newton.min_step, 1e-5 / span))
        else:   # ψ held (continuation in the parameters): one step, the whole path
            opts = replace(p.newton, initial_step=1.0, max_step=1.0, min_step=1.0)
        last = [start]

        def on_step(cs: ConvergedState):
            st = prob.accepted_contact_state
            fN = (st.normal_force[:, None] * st.normal).sum(axis=0)
            rec = _Record(ctl.psi(cs.load_factor), float(cs.u[-1]), float(np.linalg.norm(fN)),
                          np.array(cs.u), cs.problem_history, st)
            last[0] = rec
            if keep:
                self.records.append(rec)
            log.info("ψ %.4f rad: s %.4g N·m, grip %.3f N, %d nodes in contact, %.0f s",
                     rec.psi, rec.s, rec.grip, int(np.sum(st.status != OPEN)),
                     time.perf_counter() - self.t0)
            if stop_above is None:
                return False
            return rec.grip > stop_above or self._limit_point(rec)

        try:
            res = solve_load_path(ctl, start.z, 0.0, 1.0, opts, linear_solver=self.solver,
                                  on_step=on_step)
            self._absorb(res.history, start.psi, psi_to)
            self.stats["steps"] += res.n_steps
            self.stats["cutbacks"] += res.n_cutbacks
        except PreloadDivergedError as exc:
            self._absorb(exc.history, start.psi, psi_to)
            rec = last[0]
            raise GripPreloadError(
                f"grip preload diverged between mean flexion {start.psi:.4g} and "
                f"{psi_to:.4g} rad (last converged {rec.psi:.4g} rad, grip {rec.grip:.4g} N): "
                f"{exc.message}", list(self.history),
                ConvergedState(rec.z, rec.psi, rec.history), self._state(rec)) from exc
        return last[0]

    def _limit_point(self, rec: _Record) -> bool:
        """True when the ramp has passed its grip maximum or stalls at a limit point
        (``PreloadParams.grip_peak_drop`` / ``stall_*``); sets ``self.limit``."""
        p = self.setup.params
        if self.peak is None or rec.grip > self.peak.grip:
            self.peak = rec
        self.recent.append(rec)
        del self.recent[:-p.stall_steps - 1]
        if rec.grip < (1.0 - p.grip_peak_drop) * self.peak.grip:
            self.limit = (f"the grip peaks at {self.peak.grip:.4g} N (mean flexion "
                          f"{self.peak.psi:.4g} rad) and falls to {rec.grip:.4g} N beyond it")
            return True
        if len(self.recent) > p.stall_steps:
            first = self.recent[0]
            if (rec.psi - first.psi < p.stall_flexion_rad
                    and abs(rec.grip - first.grip) < p.stall_grip_rtol * max(first.grip, 1e-9)):
                self.limit = (f"the ramp stalls at a limit point: {p.stall_steps} steps advanced "
                              f"the mean flexion by {rec.psi - first.psi:.2g} rad and the grip "
                              f"by {rec.grip - first.grip:.2g} N (at {rec.grip:.4g} N)")
                return True
        return False

    def _absorb(self, hist, psi_from, psi_to):
        for h in hist:
            h = dict(h, path_rad=(psi_from, psi_to))
            self.history.append(h)
            self.stats["iterations"] += int(h.get("iterations", 0))


def _initial_history(cc: CylinderContact) -> ContactHistory:
    return ContactHistory(np.zeros(len(cc.X)), np.array(cc.X, dtype=float))


def solve_flexion(setup: PreloadSetup, mean_flexion_rad: float) -> PreloadState:
    """The grip at a prescribed moment-weighted mean flexion ψ (rad), ramped from the
    undeformed pose. Raises GripPreloadError on divergence."""
    if not 0 < mean_flexion_rad <= setup.params.max_flexion_rad:
        raise ValueError(f"mean flexion {mean_flexion_rad} rad must be in "
                         f"(0, {setup.params.max_flexion_rad}] rad (max_flexion_rad)")
    run = _Runner(setup)
    return run._state(run.advance(run.origin, float(mean_flexion_rad)))


def preload_to_grip(setup: PreloadSetup, grip_N: float,
                    grip_range=GRIP_RANGE_N) -> PreloadState:
    """The static grip whose grip force (|Σ t_N n|, N) is within ``params.grip_rtol`` of
    ``grip_N`` ∈ [10, 60] N (module docstring). See ``preload_to_grips``."""
    return preload_to_grips(setup, [grip_N], grip_range=grip_range)[0]


def preload_to_grips(setup: PreloadSetup, grips_N: Sequence[float],
                     on_level=None, grip_range=GRIP_RANGE_N) -> list[PreloadState]:
    """Static grips at several targets (each in [10, 60] N, within ``params.grip_rtol``) from
    one monotone flexion ramp.

    The ramp raises ψ until the grip passes the largest target (or ψ hits
    ``max_flexion_rad``); each target is then refined by Illinois regula falsi on G(ψ), every
    trial restarting from the ramp's converged state just below the target (a monotone
    loading path for the friction history). The ramp itself does not depend on which targets
    are asked for, so each level's state is the same whether computed alone or with others.

    ``grip_range``: the accepted targets (the paper's use is [10, 60] N; tests of the root
    search on small meshes pass a wider one).
    ``on_level(grip_N, state)`` is called as soon as a level is found (so a caller can store
    it before the next level's search, which may fail).

    Raises ValueError for a target outside [10, 60] N, GripNotReachedError when ψ reaches its
    cap or the search exhausts its budget, GripPreloadError when a step diverges; both carry
    the history and the last converged state.
    """
    targets = [check_grip_target(g, grip_range) for g in grips_N]
    p = setup.params
    run = _Runner(setup)
    tol = p.grip_rtol

    def fail(msg, best):
        raise GripNotReachedError(msg, list(run.history),
                                  ConvergedState(best.z, best.psi, best.history),
                                  run._state(best))

    out = {}
    rec = run.origin
    for target in sorted(set(targets)):
        # continue the one ramp until it passes this target, then refine from below it
        if rec.grip <= target * (1 + tol):
            rec = run.advance(rec, p.max_flexion_rad, stop_above=target * (1 + tol))
            if rec.grip < target * (1 - tol):
                if run.limit is not None:
                    fail(f"grip target {target:g} N not reached: {run.limit}; with the moment "
                         f"ratio {tuple(p.moment_ratio)} (DIP:PIP:MCP) the finger slides round "
                         f"the handle instead of pressing harder", run.peak)
                fail(f"grip target {target:g} N not reached: {rec.grip:.4g} N at the "
                     f"mean-flexion cap {p.max_flexion_rad:g} rad (max_flexion_rad)", rec)
        out[target] = run._state(_refine(run, list(run.records), target, tol, fail))
        if out[target].uncovered_min_gap_m <= 0:
            raise GripPreloadError(
                f"grip {target:g} N: a skin node outside the contact candidates reached the "
                f"handle (gap {out[target].uncovered_min_gap_m * 1e3:.3f} mm ≤ 0); widen "
                f"candidate_gap_m ({p.candidate_gap_m} m)", list(run.history),
                ConvergedState(np.array(out[target].q), out[target].mean_flexion_rad, None),
                out[target])
        if on_level is not None:
            on_level(target, out[target])
    return [out[t] for t in targets]


def _refine(run: _Runner, ramp: list, target: float, tol: float, fail) -> _Record:
    """Illinois regula falsi on y(ψ) = G(ψ) − G_t between the ramp's bracketing states."""
    def done(r):
        return abs(r.grip / target - 1.0) <= tol

    hit = [r for r in ramp if done(r)]
    if hit:
        return hit[0]
    below = [r for r in ramp if r.grip < target]
    above = [r for r in ramp if r.grip >= target]
    lo = max(below, key=lambda r: r.psi) if below else run.origin
    hi = min(above, key=lambda r: r.psi)
    y_lo, y_hi, kept = lo.grip - target, hi.grip - target, None
    for _ in range(run.setup.params.max_root_iterations):
        x = lo.psi - y_lo * (hi.psi - lo.psi) / (y_hi - y_lo)
        x = min(max(x, lo.psi + 0.01 * (hi.psi - lo.psi)), hi.psi - 0.01 * (hi.psi - lo.psi))
        base = max([r for r in ramp if r.psi <= x], key=lambda r: r.psi, default=run.origin)
        new = run.advance(base, x, keep=False)
        if done(new):
            return new
        if new.grip < target:
            lo, y_lo = new, new.grip - target
            y_hi = 0.5 * y_hi if kept == "hi" else y_hi
            kept = "hi"
        else:
            hi, y_hi = new, new.grip - target
            y_lo = 0.5 * y_lo if kept == "lo" else y_lo
            kept = "lo"
    fail(f"grip root search did not reach {target:g} N within {tol:.1%} in "
         f"{run.setup.params.max_root_iterations} iterations (last {new.grip:.4g} N)", new)
