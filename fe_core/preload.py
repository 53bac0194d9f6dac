"""Stage 1 of the paper (section 2.3): the moment-driven static grip of the FE finger.

What is solved
--------------
Static equilibrium of the P2 finger (``fe_core.mesh.FingerMesh``) in a total-Lagrangian
description, reduced by the joint kinematics of ``fe_core.model`` (rigid end faces by
elimination, DIP/PIP hinges, MCP universal joint on the palm mass M)::

    R(q) = Tᵀ [ f_int(T q) − f_c(T q) ] + K_lump q − s Σ_j r_j e_φj = 0                 (N)

- q = [free FE DOFs, joint coordinates (palm u_M, φ_mcp, PIP/DIP reference points, φ_pip,
  φ_dip), soft-tissue element pressures]; u_fe = T q (m).
- f_int: soft tissue Mooney–Rivlin (eq. 1, P2 + element pressure ``'mixed_up'``) with the
  **long-term** constants (the relaxed state a static base state is in; ABAQUS's convention,
  see ``fe_core.materials.deviatoric_weight``); bone and nail St Venant–Kirchhoff (linear
  elastic at small strain but frame invariant under the segments' rotations), HCT
  compressible neo-Hookean with the same small-strain moduli (``static_law``: SVK inverts in
  the ~40 % compression the joint moments cause in the HCT discs).
- K_lump: the joint springs k φ (Table 2) and the palm mass' ground springs K_x,y,z plus the
  two K_L links to the handle axis (handle fixed in the static stage), all linear.
- Joint moments M_j = s r_j (N·m) about the flexion axes (0, 0, −1) (positive flexes toward
  the handle), the generalised forces of the relative flexion angles φ_j; r = (r_dip, r_pip,
  r_mcp) is a constant ratio (default 0.3:1:3, ``fingervib.config`` ``moment_ratio_dip_pip_mcp``)
  and s (N·m per unit ratio, so M_dip = s r_dip) grows with the controlled flexion (Fig. 3:
  proportional loading at a constant ratio; see "Load control" below).
- f_c: skin nodes against the covered handle, an analytic cylinder of radius R_handle +
  t_covering about the z axis (``fe_core.contact``): the covering's Winkler layer with a C¹
  onset, regularised Coulomb friction μ = 0.3 (elastic slip δ = 20 µm). The contact nodes
  are either every node of the quadratic skin (``contact_nodes='p2'``: vertices and edge
  midpoints, each weighted by its share of the facets split in four, ``SkinP2``) or the P1
  vertices only ('vertices', which leaves the P2 midpoints free to sag into the handle).

The covering as the compliant contact surface
---------------------------------------------
The 1.5 mm Sorbothane covering is not meshed; it is the contact law. Its normal penalty is the
covering layer's Winkler stiffness, ε_p = E_eff / t (Pa/m) with E_eff = 3 μ_c, μ_c =
2 (C10 + C01) of Table 1 (the same layer as the linear model's contact springs,
``fe_core.model.ContactParams``): ε_p = 3 · 2 (448 407 + 563) / 0.0015 ≈ 1.80·10⁹ Pa/m. The
tangential (sticking) penalty is the layer's shear stiffness μ_c / t, ratio 1/3. The
penetration g < 0 is then the covering's compression, physical, not an error: the tissue under
it (μ ≈ 3.4–3.9 kPa, 3–8 mm thick, E ≈ 3μ) has a foundation stiffness E_t / h_t ≲ 4·10⁶ Pa/m,
≥ 100× softer (``covering_stiffness_ratio``; tested), so the covering is "virtually rigid
relative to the soft tissues" as the paper says. The compression is not limited by
augmented-Lagrangian passes (they are off for a compliant layer,
``fe_core.nonlinear.StaticProblem.augment``: it is the covering's physics, not a constraint
violation). ``penetration_tol`` (10 % of the thickness, 0.15 mm) is the range where a linear
Winkler layer is a fair model; a state beyond it is flagged (``PreloadState.max_penetration_m``
against ``penetration_tol_m``; the pipeline logs it and writes both to summary.json as
``covering_compression_m`` / ``covering_compression_limit_m``). Measured on the coarse finger
(default wide HCT discs, vertex contact): 0.16 / 0.27 / 0.38 mm at 15 / 30 / 50 N; an
incompressible neo-Hookean layer would be ~20 % stiffer than the linear law at 16 %.

Grip force (definition)
-----------------------
``grip_force_N`` = |Σ_i t_N,i n_i|: the magnitude of the resultant *normal* contact force the
finger exerts on the handle, what a force-instrumented handle (as in the experiments [22])
measures as grip. Friction is excluded (it is a reaction to the tangential sliding tendency, not
the squeezing effort); the total resultant |Σ f_i| and the sum of magnitudes Σ t_N are stored
too (``grip_total_force_N``, ``normal_force_sum_N``) — the latter is larger since the finger
wraps ~100° of the handle and the normals partly cancel.

Load control: the mean flexion, not the moment
----------------------------------------------
The moments stay in the fixed ratio r (Fig. 3) with the common scale s an *unknown*, and the
ramp prescribes the moment-weighted mean flexion ψ = Σ r_j φ_j / Σ r_j, the displacement
work-conjugate to the load pattern (``FlexionControl``: a bordered Newton system, as in
displacement-controlled / arc-length loading). Why: before and at first contact the finger
hangs on the 0.01 N·m/rad joint springs, and a moment increment swings it by ΔM/k into the
covering; the moment-driven ramp of session 1 never converged past s ≈ 0.04 N·m. The contact
law is made C¹ (onset band) and the friction regularised (elastic slip δ), so Newton sees a
continuous tangent (``fe_core.contact``); the end faces rotate exactly
(``fe_core.finite_rotation``), since the grip flexes the joints by tenths of a radian.

Root search
-----------
``preload_to_grips`` raises ψ until the grip passes each target and refines by Illinois regula
falsi on G(ψ), restarting from the ramp's converged state just below the target (a monotone
loading path for the friction history) until |G / G_target − 1| ≤ 0.5 %. One ramp serves all
levels.

HCT discs: the joint moments reach the bones through them in bending
-------------------------------------------------------------------
The moments act on the rigid end faces (the apices "constrained by the end surface of the
corresponding connective tissue/bony segment"), so each HCT disc carries its joint's moment to
its bone in bending, σ ≈ 4 M / (π r³) for a disc of radius r. With discs as wide as the bone
(r 3.5 mm at the PIP, ``FingerGeometry.hct_radius_fraction = 0``) the 4 MPa PIP disc cannot do
that: at 15 N (M_pip 0.24 N·m, σ ≈ 7 MPa) its principal stretches ran 0.29…3.1 and the single
layer of soft elements round its rim inverted (det F −0.34 at degree-4 points; 35 of the 92
soft elements with det F < 0.3 touched the PIP disc), and every ramp stalled at ~16 N
(sessions 2–4). The paper's HCT is "articular cartilage and ligament", and a finger's joints
fill most of its width, so the discs are widened into the soft tissue by default
(``hct_radius_fraction`` 0.6: r 6.8 mm at the PIP; the end faces widen with them). Measured on
the coarse finger (0.3:1:3, vertex contact, stagnation acceptance on): 15 / 30 / 50 N in one
ramp, 589 / 776 / 1110 s; at 30 N 2 soft elements at the PIP rim have det F < 0.3 (min
−0.08; with bone-wide discs 35 at 15 N), and the worst are now at the distal pad (−0.17),
the next limiter (at 50 N soft det F reaches −0.54: its peak strains are flagged). A stiffer
bone-wide PIP disc (E 17.5 MPa, not the paper's) reached 30 N too but peaked at 42 N, where
the finger slides round the handle (a limit point of this moment ratio).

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

import contextlib
import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import scipy.sparse as sp

from lumped.params import PalmArmParams

from . import joints as jt
from .atomic import atomic_write
from .finite_rotation import FaceRotations
from .contact import OPEN, ContactHistory, ContactParams, max_penetration
from .hyperelastic import (ElementGroup, deformation_gradient, element_group, mean_pressure,
                           n_unknowns)
from .materials import LinearElastic, MooneyRivlin, long_term_ratio
from .model import (REFERENCE_POINTS, ContactParams as LinearContactParams, JointParams,
                    face_coupling, joint_layout, joint_transform, skfem_mesh)
from .nonlinear import (ConvergedState, CylinderContact, NewtonOptions, PreloadDivergedError,
                        StaticProblem, solve_load_path)
from .solvers import factorize, is_symmetric, resolve_backend

__all__ = ["PreloadParams", "PreloadSetup", "PreloadState", "GripPreloadError",
           "GripNotReachedError", "build_preload", "solve_flexion", "preload_to_grip",
           "preload_to_grips", "FlexionControl", "equilibrium_check",
           "element_min_principal_log_strain", "element_jacobian_range",
           "zero_state", "long_term_material", "stiffness_modes", "static_law",
           "covering_stiffness_ratio", "SkinP2", "skin_p2",
           "contact_node_positions", "p2_node_segment",
           "GRIP_RANGE_N", "SOFT_GROUPS", "check_grip_target", "make_linear_solver"]

log = logging.getLogger(__name__)

# Bump when a change alters the preloaded state for the same inputs (part of the cache key).
PRELOAD_CODE_VERSION = "preload-2"  # 2: Newton stagnation acceptance on by default

SEGMENTS = ("distal", "middle", "proximal")
SOFT_GROUPS = ("soft_distal", "soft_middle", "soft_proximal")
GRIP_RANGE_N = (10.0, 60.0)
JOINT_ORDER = ("dip", "pip", "mcp")


# ----------------------------------------------------------------------------------------------
# Parameters and errors
# ----------------------------------------------------------------------------------------------

def _default_newton() -> NewtonOptions:
    # Residual floor (measured): Newton stagnates at |R| ≈ 4e-6 N once the grip is a few N —
    # PARDISO's backward error (~1e-9) times |K||Δu| with the 17.5 GPa bone in K — and the
    # correction energy then stalls ~1e-5 below its first value. So: |R| ≤ max(1e-6 × scale,
    # 2e-5 N) with |Δu·R| ≤ 1e-9 of the first; 2e-5 N is ≤ 2e-6 of any grip target (≥ 10 N).
    # Predictors: the secant of the last two states within a path (the Euler predictor left
    # 50–250 N of residual on the contact), the Euler one for a path's first step.
    # easy_iterations 10: a flexion step typically takes 6–9 iterations (contact set changes,
    # PARDISO's perturbed pivots on the indefinite u–p tangent make the last ones linear);
    # growing only below 6 kept the increment at its first value for hundreds of steps.
    # increments are set per path by _Runner (in rad of mean flexion), these are fallbacks
    # Stagnation acceptance: a step whose best iterate is ≤ 1e-4 of the force scale and has
    # not improved for 6 iterations is accepted. Why: the frictional contact is C¹, not C²,
    # and near a switching node Newton reaches ~1e-6 of the scale and cycles. Measured on the
    # coarse finger with the wide HCT discs (FingerGeometry.hct_radius_fraction 0.6):
    # - strict, the ramp reached 15 and 30 N, then crawled from 33 N (|R| 3e-5…1e-4 N against
    #   a 1.7e-4 N tolerance, cutback after cutback);
    # - accepting only at the 25th iteration (what would otherwise be a cutback) it passed
    #   33 N at 0.005 rad per minute, ~45 min more to 50 N (the steps never grow);
    # - with this setting it reached 50 N in 1110 s (15 / 30 N at 589 / 776 s, the same states
    #   as strict: no step before 30 N stagnates); the accepted residuals were 3e-5…7e-3 N.
    # The price: on the small test mesh an accepted step at 1.1 N leads where the ramp cannot
    # advance, so tests/fe_core/test_preload.py's root search runs strict (2 N in ~400 s).
    # Residual line search (NewtonOptions.line_search) once the best |R| has not improved for
    # 3 iterations: measured on the default preset, full steps cycled at |R| 0.2–2.5 N from
    # ψ 0.071 rad (1.1 N) on: the distal pad slides, the DIP swings ±0.003 rad per iterate
    # across the friction regularisation; from such a cycling iterate the line search
    # converged in 16 iterations (α down to 0.1, quadratic in the last five). Always on, it
    # damped ordinary non-monotone touch-down steps to α = 0.1 (NewtonOptions).
    # Correction acceptance (NewtonOptions.correction_atol, 10 µm: 1 % of the default mesh's
    # soft elements by the nail, half the contact regularisation): a near-singular soft mode
    # beside the nail kept the energy test from ever passing past 31 N on the default preset.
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


# ----------------------------------------------------------------------------------------------
# Materials and covering
# ----------------------------------------------------------------------------------------------

def long_term_material(m: MooneyRivlin) -> MooneyRivlin:
    """The relaxed (long-term) Mooney–Rivlin law of the static stage.

    Constants given as long-term are returned unchanged; instantaneous ones have their
    isochoric constants scaled by g(∞) = 1 − Σ g_i (the Prony series acts on shear only,
    eq. 3); the returned law is labelled 'long_term'.
    """
    if m.moduli == "long_term" or m.prony is None or not len(m.prony.g):
        return m
    r = long_term_ratio(m.prony)
    return replace(m, C10_Pa=r * m.C10_Pa, C01_Pa=r * m.C01_Pa, C11_Pa=r * m.C11_Pa,
                   moduli="long_term")


def static_law(name: str, m):
    """The constitutive law a group gets in the static (finite-strain) stage.

    Soft tissue: its long-term Mooney–Rivlin. Bone and nail: St Venant–Kirchhoff. Hard
    connective tissue (E = 4–17.5 MPa): the compressible neo-Hookean law with the same small-
    strain moduli, W = μ/2 (Ī1 − 3) + (J − 1)²/D1 with μ = E/(2(1+ν)), D1 = 2/K (eq. 1 with
    C10 = μ/2, C01 = C11 = 0) — why: the thin HCT discs carry the joint moments in bending
    (module docstring, "HCT discs") and reach ~40 % compression, where SVK's stress peaks and
    turns (λ = 1/√3) and its elements invert (measured with bone-wide discs: det F < 0 in
    'hct_pip' at s ≈ 0.043 N·m); the neo-Hookean isochoric part grows
    without bound as J → 0. Both equal linear elasticity at small strain, which is all the
    paper's "linearly elastic" specifies.
    """
    if isinstance(m, MooneyRivlin):
        return long_term_material(m)
    if isinstance(m, LinearElastic) and name.startswith("hct"):
        lam, mu = m.E_Pa * m.nu / ((1 + m.nu) * (1 - 2 * m.nu)), m.E_Pa / (2 * (1 + m.nu))
        K = lam + 2.0 * mu / 3.0
        return MooneyRivlin(C10_Pa=mu / 2.0, C01_Pa=0.0, C11_Pa=0.0, D1_per_Pa=2.0 / K,
                            D2_per_Pa=float("inf"), density_kg_m3=m.density_kg_m3,
                            prony=None, rayleigh=m.rayleigh)
    return m


@dataclass(frozen=True)
class SkinP2:
    """The skin as the P2 field sees it: every node of the quadratic facets.

    points_m (N_P2, 3): reference position of every P2 node (vertices first, in the mesh's
    numbering, then edge midpoints in the scalar P2 basis' numbering, = DOF // 3); facets
    (4 F, 3): each skin triangle split into four at its edge midpoints; areas_m2 (N_P2,): each
    node's share of the sub-triangles around it (a vertex A/12 of each facet, a midpoint A/4 of
    each of its two facets: together A).

    Why contact acts on all of them (``PreloadParams.contact_nodes = 'p2'``): with contact on
    the vertices only, the P2 midpoints of the skin are free to sag into the handle and each
    vertex force loads its quadratic elements like a point load. Measured on the coarse finger
    at 15 N: 56 of the 92 soft elements whose det F falls below 0.3 inside touch an active
    contact vertex (13 % of soft elements touch one).
    """
    points_m: np.ndarray
    facets: np.ndarray
    areas_m2: np.ndarray


def skin_p2(mesh, basis) -> SkinP2:
    """``SkinP2`` of a finger mesh and its scalar P2 skfem basis."""
    pts1 = np.asarray(mesh.points, dtype=float)
    sm = basis.mesh
    if basis.N != sm.p.shape[1] + sm.edges.shape[1] or not np.array_equal(
            np.asarray(basis.nodal_dofs[0]), np.arange(sm.p.shape[1])):
        raise RuntimeError("unexpected P2 numbering: vertices first, then one DOF per edge")
    edges = np.sort(np.asarray(sm.edges), axis=0)
    edge_dof = np.asarray(basis.edge_dofs[0])
    lookup = {(int(a), int(b)): int(d) for a, b, d in zip(edges[0], edges[1], edge_dof)}
    pts = np.empty((basis.N, 3))
    pts[:len(pts1)] = pts1
    pts[edge_dof] = 0.5 * (pts1[edges[0]] + pts1[edges[1]])
    f = np.asarray(mesh.skin_facets, dtype=np.int64)[:, :3]

    def mid(a, b):
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        return np.array([lookup[(int(x), int(y))] for x, y in zip(lo, hi)], dtype=np.int64)

    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
    sub = np.concatenate([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1),
                          np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)])
    return SkinP2(points_m=pts, facets=sub, areas_m2=jt.nodal_tributary_areas(pts, sub))


def p2_node_segment(mesh, basis) -> np.ndarray:
    """(N_P2,) segment index (0 distal, 1 middle, 2 proximal) of every P2 node."""
    seg = np.zeros(basis.N, dtype=int)
    eldofs = np.asarray(basis.element_dofs).T
    seg[eldofs.ravel()] = np.repeat(np.asarray(mesh.element_segment), eldofs.shape[1])
    return seg


def contact_node_positions(mesh, state) -> tuple[np.ndarray, np.ndarray]:
    """(current positions (k, 3) m, segment index (k,)) of a state's contact candidates, for
    either contact-node set (P2 midpoints included when ``state.contact_nodes == 'p2'``)."""
    from skfem import Basis, ElementTetP2
    basis = Basis(skfem_mesh(mesh), ElementTetP2(), intorder=0)
    ids = np.asarray(state.contact_node_ids, dtype=int)
    pts = skin_p2(mesh, basis).points_m
    u = np.asarray(state.displacement_m, dtype=float).reshape(-1, 3)
    return pts[ids] + u[ids], p2_node_segment(mesh, basis)[ids]


def covering_penalty(layer: jt.CoveringLayer) -> tuple[float, float]:
    """(ε_p, ε_T/ε_N): the covering's Winkler normal stiffness per area E_eff/t (Pa/m) and the
    shear/normal ratio μ_c/E_eff of the layer (the tangential penalty)."""
    return layer.E_eff_Pa / layer.thickness_m, layer.mu_Pa / layer.E_eff_Pa


def tissue_foundation_stiffness(mesh, materials: Mapping) -> float:
    """Stiffest soft-tissue foundation E_t / h_t (Pa/m) under the contact nodes.

    E_t = 3 μ (incompressible Young's modulus, μ = 2 (C10 + C01) long-term), h_t the distance
    from a contact node to the nearest bone node of its segment (the tissue layer's thickness).
    """
    pts = np.asarray(mesh.points)
    tets = np.asarray(mesh.tets)
    node_seg = np.zeros(mesh.n_nodes, dtype=int)
    node_seg[tets.ravel()] = np.repeat(np.asarray(mesh.element_segment), 4)
    bone = np.zeros(mesh.n_nodes, dtype=bool)
    bone[tets[np.asarray(mesh.element_group) == mesh.group_names.index("bone")].ravel()] = True
    best = 0.0
    for s, name in enumerate(SEGMENTS):
        m = long_term_material(materials[f"soft_{name}"])
        E_t = 3.0 * 2.0 * (m.C10_Pa + m.C01_Pa)
        c = mesh.node_sets["contact"][node_seg[mesh.node_sets["contact"]] == s]
        b = np.flatnonzero(bone & (node_seg == s))
        if c.size == 0 or b.size == 0:
            continue
        d = np.linalg.norm(pts[c][:, None, :] - pts[b][None, :, :], axis=2).min(axis=1)
        best = max(best, E_t / d.min())
    return best


def covering_stiffness_ratio(mesh, materials: Mapping,
                             contact: LinearContactParams = LinearContactParams()) -> float:
    """ε_p / max(E_t / h_t): how much stiffer the covering is than the tissue under it."""
    eps_p, _ = covering_penalty(contact.layer(mesh.covering_thickness_m))
    return eps_p / tissue_foundation_stiffness(mesh, materials)


# ----------------------------------------------------------------------------------------------
# Linear solver for Newton
# ----------------------------------------------------------------------------------------------

class _PressureCondensation:
    """Static condensation of element-local pressure unknowns out of a Newton system.

    ``blocks`` (n_blocks, n_p): the indices of each element's pressure unknowns; the pressure
    rows couple only to their own element (block-diagonal K_pp, negative definite) and to the
    element's displacements. The system [K_aa K_ap; K_pa K_pp] [x_a; x_p] = [b_a; b_p] is solved
    as (K_aa − K_ap K_pp⁻¹ K_pa) x_a = b_a − K_ap K_pp⁻¹ b_p, x_p = K_pp⁻¹ (b_p − K_pa x_a):
    the same Newton step, but the global factorisation sees no saddle-point pressure block.
    Why (measured on the coarse finger): with four pressures per element the factorised u–p
    tangent needed PARDISO's pivot perturbation, the steps were inexact, Newton stalled at
    |R| ~ 10⁻² N for 25 iterations and the ramp cut back for minutes at 0.5 N of grip.
    """

    def __init__(self, blocks: np.ndarray, n: int):
        self.blocks = np.asarray(blocks, dtype=np.int64)
        self.n = int(n)
        p = self.blocks.ravel()
        mask = np.ones(self.n, dtype=bool)
        mask[p] = False
        self.p = p
        self.a = np.flatnonzero(mask)

    def condense(self, K):
        """(K_aa − K_ap K_pp⁻¹ K_pa (csr), K_ap, K_pa, K_pp⁻¹)."""
        Kaa, Kap, Kpa, Kpp_inv = self.split(K)
        Kc = (Kaa - Kap @ Kpp_inv @ Kpa).tocsr()
        Kc.sum_duplicates()
        return Kc, Kap, Kpa, Kpp_inv

    def split(self, K):
        """(K_aa, K_ap, K_pa, K_pp⁻¹) with K_pp⁻¹ inverted block by block (sparse)."""
        nb, k = self.blocks.shape
        K = sp.csr_matrix(K)
        Ka, Kp = K[self.a], K[self.p]
        Kpp = Kp[:, self.p].tocoo()
        bi, bj = Kpp.row // k, Kpp.col // k
        if np.any(bi != bj):
            raise ValueError("pressure unknowns couple across elements: not condensable")
        B = np.zeros((nb, k, k))
        np.add.at(B, (bi, Kpp.row % k, Kpp.col % k), Kpp.data)
        inv = np.linalg.inv(B)
        idx = np.arange(nb * k).reshape(nb, k)
        r = np.repeat(idx, k, axis=1).ravel()
        c = np.tile(idx, (1, k)).ravel()
        Kpp_inv = sp.csr_matrix((inv.ravel(), (r, c)), shape=(nb * k, nb * k))
        return Ka[:, self.a], Ka[:, self.p], Kp[:, self.a], Kpp_inv


def make_linear_solver(backend: str = "auto", pressure_blocks: np.ndarray | None = None):
    """A ``linear_solver(K, b)`` for ``fe_core.nonlinear`` on ``fe_core.solvers.factorize``.

    PARDISO in real arithmetic (LDLᵀ when the tangent is symmetric, i.e. no slipping node; LU
    otherwise; measured on the coarse ramp to ψ 0.03 rad: 81 s → 40 s against the complex
    factors used before, PARDISO's share 48.6 s → 11.3 s, the same 32 Newton iterations and
    grip) with up to three steps of iterative refinement on the full system. ``pressure_blocks``
    (element-local pressure unknowns, ``_PressureCondensation``) are condensed out before the
    factorisation. A non-finite solve or one with a backward error above 1e-9 is reported as
    ``LinAlgError`` so the load step is cut back.
    """
    name = resolve_backend(backend)
    memo = {"fact": None, "n_factor": 0}

    def factor(A):
        sym = is_symmetric(A, 1e-10)
        try:
            f = factorize(A, name, symmetric=sym if name == "pardiso" else None,
                          previous=memo["fact"], real_arithmetic=name == "pardiso")
        except Exception as exc:  # PardisoError, RuntimeError (singular SuperLU)
            memo["fact"] = None
            raise np.linalg.LinAlgError(f"factorisation failed: {exc}") from exc
        memo["fact"] = f
        memo["n_factor"] += 1
        return f

    def solve(K, b):
        K = sp.csr_matrix(K)
        if pressure_blocks is not None and len(pressure_blocks):
            cond = _PressureCondensation(pressure_blocks, K.shape[0])
            Kc, Kap, Kpa, Kpp_inv = cond.condense(K)
            fa = factor(Kc)

            class _F:  # the condensed factorisation as a solve of the full system
                @staticmethod
                def solve(rhs):
                    rhs = np.asarray(rhs, dtype=float)
                    ra, rp = rhs[cond.a], rhs[cond.p]
                    xa = np.real(fa.solve(ra - Kap @ (Kpp_inv @ rp)))
                    out = np.empty_like(rhs)
                    out[cond.a] = xa
                    out[cond.p] = Kpp_inv @ (rp - Kpa @ xa)
                    return out
            f = _F
        else:
            f = factor(K)
        x = np.real(f.solve(b))
        # backward error ‖r‖ / (‖K‖‖x‖ + ‖b‖): before contact the finger hangs on the 0.01
        # N·m/rad joint springs, so a tiny moment gives a large rigid rotation x and the
        # round-off floor ε‖K‖‖x‖ is ~1e-5 of ‖b‖ — no solver beats that (SuperLU: 1.7e-5),
        # and Newton only needs a small backward error
        bn = np.linalg.norm(b)
        Kn = float(abs(K).sum(axis=1).max())

        def berr(x):
            r = b - K @ x
            return r, np.linalg.norm(r) / (Kn * np.linalg.norm(x) + bn + 1e-300)

        r, e = berr(x)
        for _ in range(3):
            if not np.isfinite(e) or e <= 1e-14:
                break
            x1 = x + np.real(f.solve(r))
            r1, e1 = berr(x1)
            if not e1 < 0.5 * e:
                break
            x, r, e = x1, r1, e1
        if not np.all(np.isfinite(x)) or not e <= 1e-9:
            raise np.linalg.LinAlgError(f"inaccurate linear solve (backward error {e:.2e})")
        return x

    solve.backend = name
    solve.memo = memo
    return solve


# ----------------------------------------------------------------------------------------------
# The static problem
# ----------------------------------------------------------------------------------------------

@dataclass
class GripProblem(StaticProblem):
    """``StaticProblem`` of the finger on the reduced unknowns q, plus the linear lumped springs
    K_lump q (joint springs, palm links). The joint moments s·m are applied by
    ``FlexionControl``, which makes s an unknown."""
    K_lump: sp.csr_matrix | None = None
    moment_vector: np.ndarray | None = None  # (n_q,) the ratio r_j on the φ_j DOFs

    def _forces(self, q, lf, need_tangent):
        R, K = super()._forces(q, lf, need_tangent)
        R = R + self.K_lump @ q
        if need_tangent:
            K = (K + self.K_lump).tocsr()
        return R, K


@dataclass
class FlexionControl:
    """Moment-driven grip under control of the mean flexion (the load-conjugate displacement).

    Unknowns z = [q; s]: the reduced displacements and the moment scale s (N·m per unit ratio,
    M_j = s r_j, the ratio r fixed: Fig. 3's proportional loading). Equations::

        R_q(q) − s m = 0                      equilibrium under the moments s r_j on φ_j
        ψ(λ) − (m · q) / Σr = 0               the moment-weighted mean flexion prescribed

    with ψ(λ) = ψ_a + λ (ψ_b − ψ_a). The tangent is the bordered, symmetric matrix
    [[K, −m], [−mᵀ/Σr, 0]] (scaled so it stays symmetric: the last row is multiplied by Σr).

    Why not ramp s itself: before contact the finger hangs on the 0.01 N·m/rad joint springs,
    so a moment increment swings it by ΔM/k into the covering and Newton chatters between
    contact sets (session 1: no moment path converged). Prescribing the work-conjugate
    displacement Σ r_j φ_j gives the same loading — the moments stay in the fixed ratio, s is
    the reaction — and a bounded motion per increment through first contact (displacement
    control of a proportional load, as arc-length methods do). The grip then grows
    monotonically with ψ, and the root search runs on ψ.
    """
    problem: GripProblem
    psi_path: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        m = np.asarray(self.problem.moment_vector, dtype=float)
        self.m = m
        self.r_sum = float(m.sum())
        self._border = sp.csr_matrix(-m[:, None])

    def psi(self, lf: float) -> float:
        a, b = self.psi_path
        return a + lf * (b - a)

    def _f(self, z, lf, need):
        q, s = z[:-1], z[-1]
        R, K = self.problem._forces(q, lf, need)
        Rz = np.concatenate([R - s * self.m, [self.r_sum * self.psi(lf) - self.m @ q]])
        if not need:
            return Rz, None
        return Rz, sp.bmat([[K, self._border], [self._border.T, None]], format="csr")

    def residual(self, z, lf):
        return self._f(z, lf, False)[0]

    def residual_and_tangent(self, z, lf):
        return self._f(z, lf, True)

    def tangent(self, z, lf):
        return self._f(z, lf, True)[1]

    def force_scale(self, z, lf) -> float:
        self.problem._forces(z[:-1], lf, False)
        return max(self.problem._scale, float(np.linalg.norm(z[-1] * self.m)))

    def get_history(self):
        return self.problem.get_history()

    def set_history(self, h):
        self.problem.set_history(h)

    def augment(self, z, lf) -> bool:
        return self.problem.augment(z[:-1], lf)

    def correction_size(self, dz) -> float:
        return self.problem.correction_size(dz[:-1])

    def commit(self, z, lf):
        self.problem.commit(z[:-1], lf)


@dataclass
class PreloadSetup:
    """Everything fixed for one mesh + materials: the element groups, reduction, contact."""
    mesh: object
    materials: dict
    palm_arm: PalmArmParams
    joints: JointParams
    contact_layer: jt.CoveringLayer
    params: PreloadParams
    basis: object                      # scalar P2 skfem basis (vector DOF = 3 node + c)
    groups: list[ElementGroup]
    T: sp.csr_matrix                   # (n_unknowns, n_q): [u_fe; p̂] = T q
    n_fe: int
    n_free: int
    layout: dict                       # joint coordinate slices in q
    problem: GripProblem
    node_segment: np.ndarray           # (N,) 0 distal, 1 middle, 2 proximal
    soft_group_index: list[int]        # indices of the soft groups in ``groups``
    palm_links: dict
    build_time_s: float = 0.0
    pressure_blocks: np.ndarray | None = None  # (n_el, n_p) q indices of element pressures
    skin: SkinP2 | None = None         # the quadratic skin when contact_nodes == 'p2'


def _reduction(mesh, vbasis, n_fe: int, n_p: int, joints: JointParams):
    """T for [u_fe; p̂] = T q: fe_core.model's rigid end faces + joint coordinates, identity on
    the pressures. Returns (T, n_free, layout with absolute slices in q, FaceRotations of the
    five end faces: their exact rigid motion, ``fe_core.finite_rotation``)."""
    frames = mesh.joints
    couplings = [face_coupling(vbasis, mesh.node_sets[ns], name, frames[j].origin)
                 for name, ns, j in REFERENCE_POINTS]
    Tc, free = jt.rigid_coupling_transform(n_fe, couplings)
    lay = joint_layout(joints.mcp_abduction_free)
    J = joint_transform(frames, lay)
    n_free = free.size
    T = sp.block_diag([(Tc @ sp.block_diag([sp.identity(n_free, format="csr"),
                                            sp.csr_matrix(J)])).tocsr(),
                       sp.identity(n_p, format="csr")], format="csr")
    layout = {k: slice(s.start + n_free, s.stop + n_free) for k, s in lay.items()}
    n_q = T.shape[1]
    theta_rows = []
    for j in range(len(couplings)):
        A = np.zeros((3, n_q))
        A[:, n_free:n_free + J.shape[1]] = J[6 * j + 3:6 * j + 6]
        theta_rows.append(A)
    rot = FaceRotations.from_couplings(couplings, theta_rows, T.shape[0])
    return T, n_free, layout, rot


def _lumped_stiffness(n_q: int, layout, links, joints: JointParams) -> sp.csr_matrix:
    """Palm ground springs + K_L (handle fixed) on u_M, joint springs k on the φ's (N/m, N·m)."""
    K = sp.lil_matrix((n_q, n_q))
    p = np.arange(layout["palm"].start, layout["palm"].stop)
    K[np.ix_(p, p)] = links["K_ground"] + links["K_L"]
    for key, k in (("mcp_flex", joints.mcp_k_flex_Nm_per_rad),
                   ("mcp_abd", joints.mcp_k_abd_Nm_per_rad),
                   ("pip_flex", joints.pip_k_flex_Nm_per_rad),
                   ("dip_flex", joints.dip_k_flex_Nm_per_rad)):
        if key in layout:
            i = layout[key].start
            K[i, i] = k
    return K.tocsr()


def build_preload(mesh, materials: Mapping, palm_arm: PalmArmParams = PalmArmParams(),
                  joints: JointParams = JointParams(),
                  contact: LinearContactParams = LinearContactParams(),
                  params: PreloadParams = PreloadParams()) -> PreloadSetup:
    """Element groups (P2), reduction T, contact candidates and lumped springs of the grip.

    materials: group name → material for every group of the mesh (e.g.
    ``config.materials.as_dict()``); a 'covering' entry, if given, overrides ``contact``'s
    covering constants (``ContactParams.from_covering``).
    """
    from skfem import Basis, ElementTetP2, ElementVector
    from .mesh import contact_candidates
    t0 = time.perf_counter()
    if "covering" in materials and isinstance(materials["covering"], MooneyRivlin):
        contact = LinearContactParams.from_covering(
            materials["covering"], normal_modulus_factor=contact.normal_modulus_factor,
            tangential_ratio=contact.tangential_ratio, thickness_m=contact.thickness_m)
    sm = skfem_mesh(mesh)
    basis = Basis(sm, ElementTetP2(), intorder=2)
    vbasis = Basis(sm, ElementVector(ElementTetP2()), intorder=0)
    n_fe = 3 * basis.N
    eg = np.asarray(mesh.element_group)
    groups, soft_idx = [], []
    off = n_fe
    for gi, name in enumerate(mesh.group_names):
        idx = np.flatnonzero(eg == gi)
        if idx.size == 0:
            continue
        m = materials[name]
        law = static_law(name, m)
        if isinstance(m, MooneyRivlin):
            g = element_group(basis, law, idx, formulation="mixed_up",
                              name=name, pressure_dof_offset=off,
                              pressure_order=params.pressure_order)
            off += g.pressure_dofs.size
            soft_idx.append(len(groups))
        elif isinstance(law, MooneyRivlin):     # HCT as neo-Hookean (ν ≤ 0.45: no locking aid)
            g = element_group(basis, law, idx, formulation="displacement", name=name)
        elif isinstance(m, LinearElastic):
            g = element_group(basis, m, idx, name=name)
        else:
            raise TypeError(f"group {name!r}: unsupported material {type(m).__name__}")
        groups.append(g)
    n_tot = n_unknowns(basis, groups)
    T, n_free, layout, rot = _reduction(mesh, vbasis, n_fe, n_tot - n_fe, joints)
    n_q = T.shape[1]

    # contact candidates: the mesh's set plus skin nodes that may touch once the tissue bulges
    layer = contact.layer(mesh.covering_thickness_m)
    eps_p, ratio = covering_penalty(layer)
    if contact.tangential_ratio is not None:
        ratio = contact.tangential_ratio
    skin = None
    if params.contact_nodes == "p2":
        skin = skin_p2(mesh, basis)
        pts, facets, all_areas = skin.points_m, skin.facets, skin.areas_m2
    elif params.contact_nodes == "vertices":
        pts, facets = np.asarray(mesh.points, dtype=float), np.asarray(mesh.skin_facets)
        all_areas = jt.nodal_tributary_areas(pts, facets)
    else:
        raise ValueError(f"contact_nodes = {params.contact_nodes!r}: 'vertices' or 'p2'")
    cand = np.union1d(mesh.node_sets["contact"],
                      contact_candidates(pts, facets,
                                         mesh.handle_radius_m + mesh.covering_thickness_m,
                                         params.candidate_gap_m, params.candidate_min_cos))
    areas = all_areas[cand]
    cparams = ContactParams(radius_m=mesh.handle_radius_m + mesh.covering_thickness_m,
                            normal_penalty_Pa_per_m=params.penalty_factor * eps_p,
                            friction_coefficient=params.friction_coefficient,
                            tangential_penalty_ratio=ratio,
                            penetration_tol_m=params.penetration_tol * layer.thickness_m,
                            onset_m=params.contact_onset_m,
                            slip_regularisation_m=params.elastic_slip_m)
    cc = CylinderContact(pts[cand].copy(), 3 * cand[:, None] + np.arange(3), areas, cparams)

    links = jt.palm_link_matrices(palm_arm, np.asarray(mesh.joints["mcp"].origin, float))
    K_lump = _lumped_stiffness(n_q, layout, links, joints)
    mvec = np.zeros(n_q)
    for j, r in zip(JOINT_ORDER, params.moment_ratio):
        mvec[layout[f"{j}_flex"].start] = r
    prob = GripProblem(groups=groups, T=T, contact=cc, K_lump=K_lump, moment_vector=mvec,
                       rotations=rot if params.finite_rotations else None, n_displacement=n_fe)
    node_seg = p2_node_segment(mesh, basis)
    return PreloadSetup(mesh=mesh, materials=dict(materials), palm_arm=palm_arm, joints=joints,
                        contact_layer=layer, params=params, basis=basis, groups=groups, T=T,
                        n_fe=n_fe, n_free=n_free, layout=layout, problem=prob,
                        node_segment=node_seg, soft_group_index=soft_idx, palm_links=links,
                        build_time_s=time.perf_counter() - t0,
                        pressure_blocks=_pressure_blocks(groups, soft_idx, n_fe, n_q, n_tot),
                        skin=skin)


# ----------------------------------------------------------------------------------------------
# Result
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class PreloadState:
    """A converged static grip (SI). Arrays are per contact-candidate node where prefixed
    ``contact_`` (status 0 open, 1 stick, 2 slip, as ``fe_core.contact``)."""
    mesh_hash: str
    q: np.ndarray                       # reduced unknowns (restart vector)
    displacement_m: np.ndarray          # (3 N_P2,) FE displacement, DOF 3·node + component
    pressure_Pa: np.ndarray             # (n_soft_elements,) element pressures p = U'(θ)
    moment_ratio: tuple[float, float, float]
    moment_scale_Nm: float              # s; M_j = s r_j
    moments_Nm: tuple[float, float, float]  # DIP, PIP, MCP
    grip_force_N: float                 # |Σ t_N n| (see module docstring)
    grip_total_force_N: float           # |Σ f_c| incl. friction
    normal_force_sum_N: float           # Σ t_N
    contact_node_ids: np.ndarray
    contact_normal_force_N: np.ndarray
    contact_pressure_Pa: np.ndarray
    contact_status: np.ndarray
    contact_gap_m: np.ndarray
    contact_normal: np.ndarray          # (k, 3) outward handle normal at the node
    contact_tangential_force_N: np.ndarray  # (k, 3)
    contact_multipliers_N: np.ndarray   # AL history (restart)
    contact_stick_points_m: np.ndarray  # (k, 3) friction history (restart)
    max_contact_pressure_Pa: tuple[float, float, float]   # distal, middle, proximal
    max_compressive_log_strain: float   # −min principal log strain over soft tissue (> 0)
    max_compressive_log_strain_per_segment: tuple[float, float, float]
    max_penetration_m: float
    penetration_tol_m: float
    joint_rotations_rad: dict           # |θ| of each end-face reference point
    palm_displacement_m: np.ndarray     # (3,)
    palm_link_force_N: np.ndarray       # (3,) force of the links on M
    newton_iterations: int
    n_steps: int
    n_cutbacks: int
    wall_time_s: float
    history: tuple = ()
    uncovered_min_gap_m: float = float("inf")  # smallest gap of skin nodes outside the
                                               # contact candidates (must stay > 0)
    flexion_rad: tuple = ()             # relative flexion φ_dip, φ_pip, φ_mcp
    mean_flexion_rad: float = 0.0       # the controlled ψ = Σ r_j φ_j / Σ r_j
    pressure_order: int = 0             # soft-tissue pressure of the solve (PreloadParams);
                                        # 0 for files written before it was stored
    contact_nodes: str = "vertices"     # PreloadParams.contact_nodes of the solve

    @property
    def max_joint_rotation_rad(self) -> float:
        return float(max(self.joint_rotations_rad.values())) if self.joint_rotations_rad else 0.0

    @property
    def n_in_contact(self) -> int:
        return int(np.sum(self.contact_status != OPEN))

    def contact_resultant_N(self) -> np.ndarray:
        """Σ (t_N n + f_T): force of the handle on the finger (N)."""
        return (self.contact_normal_force_N[:, None] * self.contact_normal
                + self.contact_tangential_force_N).sum(axis=0)

    # ------------------------------------------------------------------ persistence
    _ARRAYS = ("q", "displacement_m", "pressure_Pa", "contact_node_ids",
               "contact_normal_force_N", "contact_pressure_Pa", "contact_status",
               "contact_gap_m", "contact_normal", "contact_tangential_force_N",
               "contact_multipliers_N", "contact_stick_points_m", "palm_displacement_m",
               "palm_link_force_N")

    def save(self, path) -> None:
        """Atomic ``.npz`` (temporary file in the same folder + ``os.replace``)."""
        path = Path(path)
        scal = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if f.name not in self._ARRAYS}
        payload = {k: np.asarray(getattr(self, k)) for k in self._ARRAYS}
        payload["__scalars__"] = np.array(json.dumps(scal, default=_json_default))
        atomic_write(path, lambda fh: np.savez(fh, **payload))

    @classmethod
    def load(cls, path) -> "PreloadState":
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
            scal = json.loads(str(data.pop("__scalars__")))
        except Exception as err:
            raise ValueError(f"PreloadState file {path} is unreadable or corrupt: {err!r}") \
                from err
        for k in ("moment_ratio", "moments_Nm", "max_contact_pressure_Pa",
                  "max_compressive_log_strain_per_segment", "flexion_rad"):
            scal[k] = tuple(scal[k])
        scal["history"] = tuple(scal["history"])
        return cls(**scal, **data)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    return str(o)


def _clean_history(hist) -> tuple:
    """Records as plain JSON-able dicts (floats, ints, strings, lists)."""
    return tuple(json.loads(json.dumps(h, default=_json_default)) for h in hist)


# ----------------------------------------------------------------------------------------------
# Post-processing of a converged q
# ----------------------------------------------------------------------------------------------

def min_principal_log_strain(group: ElementGroup, u: np.ndarray) -> np.ndarray:
    """Per element the smallest principal logarithmic strain ln λ_min = ½ ln eig_min(FᵀF)
    over its quadrature points (negative in compression)."""
    F = deformation_gradient(group, u)
    C = np.swapaxes(F, -1, -2) @ F
    ev = np.linalg.eigvalsh(C)[..., 0]
    return 0.5 * np.log(ev.min(axis=1))


def _deformation_gradient_on_mesh(mesh, displacement_m: np.ndarray, intorder: int) -> np.ndarray:
    """F (E, Q, 3, 3) of the P2 displacement field (DOF 3·node + component on scikit-fem's P2
    numbering, as ``PreloadState.displacement_m``) at degree-``intorder`` quadrature points."""
    from skfem import Basis, ElementTetP2, ElementVector

    from .mesh import to_skfem
    basis = Basis(to_skfem(mesh), ElementVector(ElementTetP2()), intorder=intorder)
    u = np.asarray(displacement_m, dtype=float)
    if u.shape != (basis.N,):
        raise ValueError(f"displacement has {u.size} DOFs, the P2 mesh {basis.N}")
    G = basis.interpolate(u).grad                  # (3, 3, E, Q): ∂u_i/∂X_J
    F = np.eye(3)[:, :, None, None] + G
    return np.moveaxis(F, (0, 1), (-2, -1))


def element_min_principal_log_strain(mesh, displacement_m: np.ndarray) -> np.ndarray:
    """Per tetrahedron of ``mesh`` (all groups) the smallest principal logarithmic strain of
    the P2 displacement field, min over the degree-2 quadrature points (those of the static
    solve). Negative in compression: the paper's Fig. 5 maps −LE_min ("maximal compressive
    LE")."""
    F = _deformation_gradient_on_mesh(mesh, displacement_m, 2)
    ev = np.linalg.eigvalsh(np.swapaxes(F, -1, -2) @ F)[..., 0]
    return 0.5 * np.log(ev.min(axis=1))


def skin_overclosure_m(mesh, displacement_m: np.ndarray) -> dict:
    """How far the deformed skin reaches into the covered handle (m; > 0: inside the contact
    radius R = handle + covering), separately for the skin's vertices and for the midpoints of
    its quadratic (P2) facets: ``{"vertices": max(R − r), "midpoints": max(R − r)}``.

    Why: with contact on the vertices only (``PreloadParams.contact_nodes = 'vertices'``) the
    P2 midpoints carry no contact and can sag through the covering. Measured on the coarse
    shipped states: vertices 0.16 / 0.38 mm, midpoints 2.8 / 5.0 mm at 15 / 50 N (the handle
    itself begins 1.5 mm inside R); default preset at 15 N: 0.13 vs 1.8 mm.
    """
    from skfem import Basis, ElementTetP2

    from .mesh import to_skfem
    basis = Basis(to_skfem(mesh), ElementTetP2(), intorder=1)
    skin = skin_p2(mesh, basis)
    nodes = np.unique(skin.facets)
    u = np.asarray(displacement_m, dtype=float).reshape(-1, 3)
    if u.shape[0] != basis.N:
        raise ValueError(f"displacement has {u.shape[0]} nodes, the P2 mesh {basis.N}")
    x = skin.points_m[nodes] + u[nodes]
    R = mesh.handle_radius_m + mesh.covering_thickness_m
    over = R - np.hypot(x[:, 0], x[:, 1])
    vert = nodes < len(mesh.points)
    return {"vertices": float(over[vert].max()), "midpoints": float(over[~vert].max())}


def element_jacobian_range(mesh, displacement_m: np.ndarray, intorder: int = 4):
    """Per tetrahedron (min, max) of det F over degree-``intorder`` quadrature points: a
    distortion check finer than the solve's degree-2 points. Why: the mean-dilatation soft
    tissue enforces only each element's mean J; measured on the coarse finger at 15 N, soft
    elements range from J = −0.34 to 3.3 inside at degree 4 while every degree-2 point is
    positive, which makes the strain figures of such elements unreliable."""
    J = np.linalg.det(_deformation_gradient_on_mesh(mesh, displacement_m, intorder))
    return J.min(axis=1), J.max(axis=1)


def joint_rotations(q: np.ndarray, layout) -> dict[str, float]:
    """|θ| (rad) of the five end-face reference points from the joint coordinates of q.

    The kinematic coupling is linear (small rotation): a face point moves by θ × d, so its
    distance to the apex grows by the factor √(1 + |θ|²) ≈ 1 + |θ|²/2 — the spurious stretch
    of the rigid faces; it stays negligible while |θ| ≲ 0.1 rad (0.5 %).
    """
    n = np.array([0.0, 0.0, -1.0])
    phi = {j: float(q[layout[f"{j}_flex"].start]) for j in JOINT_ORDER}
    th_pip = q[layout["pip_ref"]][3:]
    th_dip = q[layout["dip_ref"]][3:]
    return {"mcp_proximal": abs(phi["mcp"]),
            "pip_proximal": float(np.linalg.norm(th_pip)),
            "pip_middle": float(np.linalg.norm(th_pip + phi["pip"] * n)),
            "dip_middle": float(np.linalg.norm(th_dip)),
            "dip_distal": float(np.linalg.norm(th_dip + phi["dip"] * n))}


def element_mean_pressure(group: ElementGroup, full: np.ndarray) -> np.ndarray:
    """(E,) element-mean pressure p (Pa) of a mixed soft-tissue group from the full vector."""
    E = len(group.dofs)
    return mean_pressure(group, group.pressure_scale[:, None]
                         * full[group.pressure_dofs.reshape(E, -1)])


def _make_state(setup: PreloadSetup, q: np.ndarray, s: float, cstate, history: ContactHistory,
                stats: dict, hist: Sequence) -> PreloadState:
    prob = setup.problem
    full = prob.full(q, 0.0)
    u = full[:setup.n_fe]
    pres = [element_mean_pressure(setup.groups[i], full) for i in setup.soft_group_index]
    pressure = np.concatenate(pres) if pres else np.zeros(0)
    cc = prob.contact
    ids = cc.node_dofs[:, 0] // 3
    seg = setup.node_segment[ids]
    pmax = tuple(float(cstate.pressure[seg == k].max(initial=0.0)) for k in range(3))
    eseg = np.asarray(setup.mesh.element_segment)
    strain_seg = [0.0, 0.0, 0.0]
    for i in setup.soft_group_index:
        g = setup.groups[i]
        e = min_principal_log_strain(g, u)
        elems = setup.mesh.group_elements(g.name)
        for k in range(3):
            sel = eseg[elems] == k
            if np.any(sel):
                strain_seg[k] = max(strain_seg[k], float(-e[sel].min()))
    fN = (cstate.normal_force[:, None] * cstate.normal).sum(axis=0)
    uM = q[setup.layout["palm"]]
    links = setup.palm_links
    r = np.asarray(setup.params.moment_ratio, float)
    phi = tuple(float(q[setup.layout[f"{j}_flex"].start]) for j in JOINT_ORDER)
    return PreloadState(
        mesh_hash=setup.mesh.content_hash() if hasattr(setup.mesh, "content_hash") else "",
        q=np.array(q), displacement_m=np.array(u), pressure_Pa=pressure,
        moment_ratio=tuple(float(x) for x in r), moment_scale_Nm=float(s),
        moments_Nm=tuple(float(s * x) for x in r),
        grip_force_N=float(np.linalg.norm(fN)),
        grip_total_force_N=float(np.linalg.norm(cstate.total_force)),
        normal_force_sum_N=float(cstate.normal_force.sum()),
        contact_node_ids=ids.copy(), contact_normal_force_N=cstate.normal_force.copy(),
        contact_pressure_Pa=cstate.pressure.copy(), contact_status=cstate.status.copy(),
        contact_gap_m=cstate.gap.copy(), contact_normal=cstate.normal.copy(),
        contact_tangential_force_N=cstate.tangential_force.copy(),
        contact_multipliers_N=history.multipliers.copy(),
        contact_stick_points_m=history.stick_points.copy(),
        max_contact_pressure_Pa=pmax, max_compressive_log_strain=float(max(strain_seg)),
        max_compressive_log_strain_per_segment=tuple(strain_seg),
        max_penetration_m=max_penetration(cstate),
        penetration_tol_m=cc.params.penetration_tol_m,
        joint_rotations_rad=joint_rotations(q, setup.layout),
        palm_displacement_m=np.array(uM),
        palm_link_force_N=-(links["K_ground"] + links["K_L"]) @ uM,
        newton_iterations=int(stats.get("iterations", 0)), n_steps=int(stats.get("steps", 0)),
        n_cutbacks=int(stats.get("cutbacks", 0)), wall_time_s=float(stats.get("wall", 0.0)),
        history=_clean_history(hist), flexion_rad=phi,
        uncovered_min_gap_m=_uncovered_min_gap(setup, u),
        mean_flexion_rad=float(np.dot(r, phi) / r.sum()),
        pressure_order=int(setup.params.pressure_order),
        contact_nodes=str(setup.params.contact_nodes))


def _uncovered_min_gap(setup: PreloadSetup, u: np.ndarray) -> float:
    """Smallest gap (m) to the covered handle of the skin nodes that are *not* contact
    candidates: they are not checked for contact, so a grip that brings one of them to the
    surface (g ≤ 0) is invalid (``preload_to_grips`` refuses it)."""
    if setup.skin is not None:
        pts, skin = setup.skin.points_m, np.unique(setup.skin.facets)
    else:   # the vertex-contact model's own check (its midpoints are not contact points)
        pts = np.asarray(setup.mesh.points, dtype=float)
        skin = np.unique(np.asarray(setup.mesh.skin_facets)[:, :3])
    other = np.setdiff1d(skin, setup.problem.contact.node_dofs[:, 0] // 3)
    if other.size == 0:
        return float("inf")
    x = pts[other] + u.reshape(-1, 3)[other]
    R = setup.problem.contact.params.radius_m
    return float((np.linalg.norm(x[:, :2], axis=1) - R).min())


def zero_state(setup: PreloadSetup) -> PreloadState:
    """The unloaded grip pose (s = 0, no contact force) as a PreloadState."""
    prob = setup.problem
    q = np.zeros(setup.T.shape[1])
    cc = prob.contact
    st = prob.contact_state(q, 0.0)
    return _make_state(setup, q, 0.0, st, cc.history, {}, ())


# ----------------------------------------------------------------------------------------------
# Load path and root search
# ----------------------------------------------------------------------------------------------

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


def _pressure_blocks(groups, soft_idx, n_fe: int, n_q: int, n_tot: int) -> np.ndarray:
    """(n_el, n_p) indices in q of each soft-tissue element's pressure unknowns (T is the
    identity on the pressures, which are the last n_tot − n_fe entries of q)."""
    off = n_q - (n_tot - n_fe) - n_fe
    blocks = [groups[i].pressure_dofs.reshape(len(groups[i].dofs), -1) + off for i in soft_idx]
    return np.concatenate(blocks) if blocks else np.zeros((0, 1), dtype=np.int64)


class _Runner:
    """Follows the flexion-controlled path, keeping every converged state and all statistics."""

    def __init__(self, setup: PreloadSetup):
        self.setup = setup
        # condense only P1disc's four pressures per element; measured on the test mesh to a
        # mean flexion of 0.02 rad: P1disc 2.7 → 1.1 s per Newton iteration, P2–P0 2.0 → 1.7 s
        # but 62 instead of 50 iterations (101 vs 108 s), so P2–P0 keeps the plain u–p solve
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
        opts = replace(p.newton, initial_step=min(1.0, p.flexion_step_rad / span),
                       max_step=min(1.0, p.max_flexion_step_rad / span),
                       min_step=min(p.newton.min_step, 1e-5 / span))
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


@contextlib.contextmanager
def _at_state(setup: PreloadSetup, state: PreloadState):
    """(FlexionControl, z = [q; s]) to evaluate the bordered problem at a stored state with
    its own friction history; the setup's contact history is restored afterwards."""
    prob = setup.problem
    saved = prob.get_history()
    try:
        prob.set_history(ContactHistory(np.array(state.contact_multipliers_N, dtype=float),
                                        np.array(state.contact_stick_points_m, dtype=float)))
        ctl = FlexionControl(prob)
        ctl.psi_path = (state.mean_flexion_rad, state.mean_flexion_rad)
        yield ctl, np.concatenate([np.asarray(state.q, float), [state.moment_scale_Nm]])
    finally:
        prob.set_history(saved)


def stiffness_modes(setup: PreloadSetup, state: PreloadState, k: int = 4,
                    shift: float = -1.0) -> list[dict]:
    """The k eigenpairs of the load-controlled tangent at ``state`` nearest ``shift``
    (symmetric part, element pressures condensed), with where each mode lives.

    A diagnostic of limit points and spurious modes: at a limit load in the moment scale one
    eigenvalue crosses zero; a *global* mode there (joint rotations, segments sliding) is
    the structure's, a *localised* one (a few nodes) the discretisation's. Eigenvalues are in
    the unknowns' mixed units (N/m for displacements, N·m/rad for joint angles). Each entry:
    ``eigenvalue``, ``participation`` (Σ|u_i|²)²/(n Σ|u_i|⁴) of the nodal displacement
    magnitudes (1: every node alike, ~1/n: one node), ``top_node``, ``top_node_groups`` (the
    material groups of the elements around it), ``top_node_in_contact`` (a contact candidate
    with t_N > 0), ``joint_fraction`` (share of the mode's norm on the joint coordinates).
    Measured on the shipped coarse 15 N P2–P0 state: eigenvalue −1.36, participation 5e-4,
    at a soft_middle contact node whose elements have det F 0.07 … 2.1.
    """
    import scipy.sparse.linalg as spla
    chk = equilibrium_check(setup, state)          # same mesh, formulation, unknowns
    prob = setup.problem
    with _at_state(setup, state) as (ctl, z):
        _, Kz = ctl.residual_and_tangent(z, 1.0)
    n = Kz.shape[0] - 1
    Kq = sp.csr_matrix(Kz)[:n][:, :n]
    cond = _PressureCondensation(setup.pressure_blocks, n)
    Kc = cond.condense(Kq)[0].tocsc()
    vals, vecs = spla.eigsh(0.5 * (Kc + Kc.T), k=k, sigma=shift, which="LM")
    el_nodes = np.asarray(setup.basis.element_dofs).T
    groups = np.asarray(setup.mesh.element_group)
    cand = prob.contact.node_dofs[:, 0] // 3
    in_contact = set(cand[np.asarray(state.contact_normal_force_N) > 0].tolist()) \
        if len(state.contact_normal_force_N) == len(cand) else set()
    joint = np.zeros(n, dtype=bool)
    joint[setup.n_free:max(sl.stop for sl in setup.layout.values())] = True
    out = []
    for i in np.argsort(vals):
        v = np.zeros(n)
        v[cond.a] = vecs[:, i]
        u = np.asarray(setup.T[:setup.n_fe] @ v)
        un = np.linalg.norm(u.reshape(-1, 3), axis=1)
        top = int(np.argmax(un))
        near = np.flatnonzero((el_nodes == top).any(axis=1))
        out.append({
            "eigenvalue": float(vals[i]),
            "participation": float((un ** 2).sum() ** 2 / (len(un) * (un ** 4).sum() + 1e-300)),
            "top_node": top,
            "top_node_groups": sorted({setup.mesh.group_names[g] for g in groups[near]}),
            "top_node_in_contact": top in in_contact,
            "joint_fraction": float(np.linalg.norm(v[joint]) / np.linalg.norm(v)),
            "residual_N": chk["residual_N"]})
    return out


def equilibrium_check(setup: PreloadSetup, state: PreloadState) -> dict:
    """Re-evaluate the equilibrium of a stored state (a cache entry, or a reference state
    shipped with the tests) with the *current* code, mesh and parameters.

    Returns ``residual_N`` (|R_q(q) − s m|, the out-of-balance generalised force with the
    state's own friction history), ``force_scale_N`` (what the Newton tolerance is relative
    to), ``tolerance_N`` (the largest residual the setup's Newton accepts at that scale:
    converged, atol + rtol × scale, or a stagnated best iterate, stagnation_rtol × scale) and
    the recomputed ``grip_force_N``. A state from another mesh raises ValueError.
    (Newton's own energy-test acceptance is rtol × max(the step's first residual, the scale),
    recorded per step as ``force_tolerance`` in the state's history: after a predictor with a
    large residual it can exceed ``tolerance_N``. Measured on the tests' small mesh with its
    strict setup: a 2 N state accepted at |R| 4.2e-5 N against 2.2e-3 N, ``tolerance_N``
    3.0e-5 N. With the default stagnation acceptance ``tolerance_N`` is 1e-4 × the scale.)
    Does not change the setup's contact history.
    """
    mesh_hash = setup.mesh.content_hash() if hasattr(setup.mesh, "content_hash") else ""
    if state.mesh_hash and mesh_hash and state.mesh_hash != mesh_hash:
        raise ValueError(f"preload state is for mesh {state.mesh_hash}, not {mesh_hash}")
    if state.contact_nodes != setup.params.contact_nodes:
        raise ValueError(f"preload state has contact on {state.contact_nodes!r} nodes, the "
                         f"setup on {setup.params.contact_nodes!r}")
    if state.pressure_order != setup.params.pressure_order:
        raise ValueError(f"preload state was solved with pressure order {state.pressure_order}, "
                         f"the setup uses {setup.params.pressure_order}")
    n_q = setup.T.shape[1]
    if np.shape(state.q) != (n_q,):
        raise ValueError(f"preload state has {np.size(state.q)} unknowns, the setup {n_q}")
    with _at_state(setup, state) as (ctl, z):
        R = ctl.residual(z, 1.0)
        scale = ctl.force_scale(z, 1.0)
        st = setup.problem.contact_state(z[:-1], 1.0)
    fN = (st.normal_force[:, None] * st.normal).sum(axis=0)
    opts = setup.params.newton
    tol = opts.atol + opts.rtol * scale
    if opts.stagnation_rtol is not None:
        tol = max(tol, opts.stagnation_rtol * scale)
    return {"residual_N": float(np.linalg.norm(R[:-1])), "force_scale_N": float(scale),
            "tolerance_N": float(tol), "grip_force_N": float(np.linalg.norm(fN))}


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
