"""Parameters, constants and errors of the static grip (``fe_core.preload``).

``PRELOAD_CODE_VERSION`` is part of the preload cache key (``fingervib.pipeline``'s
``preload_inputs``; shipped preload states are named by it): bump it when a change alters the
preloaded state for the same inputs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..nonlinear import NewtonOptions, PreloadDivergedError

# Bump when a change alters the preloaded state for the same inputs (part of the cache key).
PRELOAD_CODE_VERSION = "preload-2"  # 2: Newton stagnation acceptance on by default

SOFT_GROUPS = ("soft_distal", "soft_middle", "soft_proximal")
GRIP_RANGE_N = (10.0, 60.0)
JOINT_ORDER = ("dip", "pip", "mcp")


# ----------------------------------------------------------------------------------------------
# Parameters and errors
# ----------------------------------------------------------------------------------------------

def _default_newton() -> NewtonOptions:
    # Residual floor: Newton stagnates at |R| ≈ 4e-6 N once the grip is a few N — PARDISO's
    # backward error (~1e-9) times |K||Δu| with the 17.5 GPa bone in K — and the correction
    # energy then stalls ~1e-5 below its first value. So: |R| ≤ max(1e-6 × scale, 2e-5 N)
    # with |Δu·R| ≤ 1e-9 of the first; 2e-5 N is ≤ 2e-6 of any grip target (≥ 10 N).
    # Predictors: the secant of the last two states within a path (the Euler predictor leaves
    # 50–250 N of residual on the contact), the Euler one for a path's first step.
    # easy_iterations 10: a flexion step typically takes 6–9 iterations (contact set changes,
    # PARDISO's perturbed pivots on the indefinite u–p tangent make the last ones linear);
    # growing only below 6 keeps the increment at its first value for hundreds of steps.
    # increments are set per path by _Runner (in rad of mean flexion), these are fallbacks
    # Stagnation acceptance: a step whose best iterate is ≤ 1e-4 of the force scale and has
    # not improved for 6 iterations is accepted. Why: the frictional contact is C¹, not C²,
    # and near a switching node Newton reaches ~1e-6 of the scale and cycles; strict, the
    # coarse ramp crawls from 33 N on (cutback after cutback), accepting only at the 25th
    # iteration it never grows its steps again. With this setting the coarse finger reaches
    # 15 / 30 / 50 N in one ramp, the same 15 / 30 N states as strict (bench/bench_preload.py).
    # The price: on the small test mesh an accepted step at 1.1 N leads where the ramp cannot
    # advance, so tests/fe_core/test_preload.py's root search runs strict.
    # Residual line search (NewtonOptions.line_search) once the best |R| has not improved for
    # 3 iterations: on the default preset full steps cycle at |R| 0.2–2.5 N from ψ 0.071 rad
    # (1.1 N) on (the distal pad slides, the DIP swings across the friction regularisation);
    # the line search converges from such an iterate. Always on, it would damp ordinary
    # non-monotone touch-down steps to α = 0.1 (NewtonOptions).
    # Correction acceptance (NewtonOptions.correction_atol, 10 µm: 1 % of the default mesh's
    # soft elements by the nail, half the contact regularisation): a near-singular soft mode
    # beside the nail keeps the energy test from ever passing past 31 N on the default preset.
    return NewtonOptions(rtol=1e-6, atol=2e-5, energy_rtol=1e-9, initial_step=0.05,
                         max_step=0.2, max_iter=25,
                         min_step=1e-4, tangent_predictor=True, secant_predictor=True,
                         easy_iterations=10, stagnation_rtol=1e-4, stagnation_iterations=6,
                         line_search=True, line_search_after=3, correction_atol=1e-5)


@dataclass(frozen=True)
class PreloadParams:
    """Settings of the static grip (SI).

    moment_ratio         (r_dip, r_pip, r_mcp): M_j = s r_j (N·m), constant during the ramp
    friction_coefficient Coulomb μ (paper 0.3)
    penalty_factor       normal penalty / the covering's Winkler stiffness E_eff/t (1: the
                         physical layer)
    contact_onset_m      c0 of the C¹ onset of the layer law (``fe_core.contact``), m
    elastic_slip_m       δ of the regularised Coulomb friction (``fe_core.contact``), m: the
                         slip at which |f_T| = μ t_N/√2; ABAQUS's default elastic slip is
                         0.5 % of the contact element size (4 mm on coarse meshes → 20 µm)
    penetration_tol      fraction of the covering thickness its compression may reach; beyond
                         it the linear Winkler layer is out of its range (flagged, see
                         ``PreloadState.max_penetration_m``)
    candidate_gap_m      skin nodes with an initial gap below this (and facing the handle,
                         cosine ≥ candidate_min_cos) are contact candidates; wider than the
                         mesh's 'contact' set because the compressed tissue bulges sideways
                         and the curling finger rolls (measured: 4 mm / cos ≥ 0.3 let a node
                         0.6 mm into the handle at 5 N; every state's
                         ``uncovered_min_gap_m`` is checked)
    finite_rotations     exact rigid motion of the end faces (``fe_core.finite_rotation``);
                         False: the linear coupling (only for small-rotation checks)
    flexion_step_rad     first increment of the controlled mean flexion ψ (rad)
    max_flexion_step_rad largest increment of ψ (rad)
    max_flexion_rad      ψ above which a grip target counts as unreachable (rad)
    grip_peak_drop       the ramp ends as past its grip maximum when the grip falls this
                         fraction below the largest grip seen (the finger slides/curls round
                         the handle: G(ψ) has a maximum, higher targets are unreachable)
    stall_steps, stall_flexion_rad, stall_grip_rtol
                         ... or when the last ``stall_steps`` accepted steps together advance
                         ψ by less than ``stall_flexion_rad`` and the grip by less than
                         ``stall_grip_rtol`` (Newton creeping along a limit point: measured on
                         the coarse finger at 16 N, 0.0003 rad per 60 s step)
    grip_rtol            root-search tolerance on the grip force (0.5 %)
    pressure_order       soft-tissue pressure per element: 0 constant (P2–P0, default), 1
                         linear discontinuous (P2–P1disc); ``fe_core.hyperelastic``
    element              displacement element of the solids: 'p2' (default) or 'ccr' (the 3-D
                         Crouzeix–Raviart element, P2 + face and cell bubbles,
                         ``fe_core.solid_element``; with ``pressure_order`` 1 the inf–sup
                         stable P2+–P1disc pair of issue 20)
    contact_nodes        skin nodes the contact acts on: 'p2' (every node of the quadratic
                         skin facets, ``SkinP2``; default) or 'vertices' (the P1 nodes only,
                         whose P2 midpoints sink through the covering: ``skin_overclosure_m``)
    backend              linear solver for Newton (``fe_core.solvers.factorize``)
    """
    moment_ratio: tuple[float, float, float] = (0.3, 1.0, 3.0)  # fingervib/default.toml
    friction_coefficient: float = 0.3
    penalty_factor: float = 1.0
    contact_onset_m: float = 2e-5
    elastic_slip_m: float = 2e-5
    penetration_tol: float = 0.1
    candidate_gap_m: float = 0.012
    candidate_min_cos: float = -1.0
    finite_rotations: bool = True
    flexion_step_rad: float = 0.004
    max_flexion_step_rad: float = 0.02
    max_flexion_rad: float = 1.2
    grip_peak_drop: float = 0.01
    stall_steps: int = 6
    stall_flexion_rad: float = 0.004
    stall_grip_rtol: float = 0.002
    grip_rtol: float = 0.005
    max_root_iterations: int = 15
    pressure_order: int = 0
    element: str = "p2"
    contact_nodes: str = "p2"
    newton: NewtonOptions = field(default_factory=_default_newton)
    backend: str = "auto"

    def __post_init__(self):
        r = np.asarray(self.moment_ratio, dtype=float)
        if r.shape != (3,) or np.any(r < 0) or r.sum() <= 0 or not np.all(np.isfinite(r)):
            raise ValueError(f"moment_ratio {self.moment_ratio} must be 3 non-negative values "
                             "(DIP, PIP, MCP) with a positive sum")
        if not 0 < self.flexion_step_rad <= self.max_flexion_step_rad < self.max_flexion_rad:
            raise ValueError("need 0 < flexion_step_rad ≤ max_flexion_step_rad < "
                             f"max_flexion_rad, got {self.flexion_step_rad}, "
                             f"{self.max_flexion_step_rad}, {self.max_flexion_rad}")
        if not (0 < self.grip_peak_drop < 0.5 and self.stall_steps >= 2
                and self.stall_flexion_rad > 0 and self.stall_grip_rtol > 0):
            raise ValueError("need 0 < grip_peak_drop < 0.5, stall_steps ≥ 2, "
                             "stall_flexion_rad > 0 and stall_grip_rtol > 0")
        if self.element not in ("p2", "ccr"):
            raise ValueError(f"element {self.element!r}: 'p2' or 'ccr'")
        if not 0 < self.grip_rtol < 0.1:
            raise ValueError(f"grip_rtol {self.grip_rtol} must be in (0, 0.1)")
        if not (self.penalty_factor > 0 and self.contact_onset_m >= 0
                and self.penetration_tol > 0):
            raise ValueError("penalty_factor and penetration_tol must be > 0, "
                             "contact_onset_m ≥ 0")


class GripPreloadError(PreloadDivergedError):
    """The grip preload failed. ``history``: all step/iteration records (dicts);
    ``last_converged_state``: ``fe_core.nonlinear.ConvergedState`` (reduced q, load factor,
    contact history); ``last_preload_state``: the same as a ``PreloadState`` (or None)."""

    def __init__(self, message, history, last_converged_state, last_preload_state=None):
        super().__init__(message, history, last_converged_state)
        self.last_preload_state = last_preload_state


class GripNotReachedError(GripPreloadError):
    """The load path converged but the grip target was not reached (moment cap hit, or the
    root search did not meet the tolerance in its iteration budget)."""


def check_grip_target(grip_N, grip_range=GRIP_RANGE_N) -> float:
    """The target grip (N) if in ``grip_range`` ([10, 60] N), else ValueError naming the value
    and the range."""
    lo, hi = grip_range
    ok = (isinstance(grip_N, (int, float, np.floating)) and not isinstance(grip_N, bool)
          and math.isfinite(grip_N) and lo <= grip_N <= hi)
    if not ok:
        raise ValueError(f"grip target {grip_N!r} N is outside the accepted range "
                         f"[{lo:g}, {hi:g}] N")
    return float(grip_N)
