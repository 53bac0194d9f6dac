"""The static grip problem: materials of the static stage, the covering as the contact law,
the reduced unknowns and the flexion control (``build_preload``).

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
``fe_core.model.CoveringSpringParams``): ε_p = 3 · 2 (448 407 + 563) / 0.0015 ≈ 1.80·10⁹ Pa/m.
The tangential (sticking) penalty is the layer's shear stiffness μ_c / t, ratio 1/3. The
penetration g < 0 is then the covering's compression, physical, not an error: the tissue under
it (μ ≈ 3.4–3.9 kPa, 3–8 mm thick, E ≈ 3μ) has a foundation stiffness E_t / h_t ≲ 4·10⁶ Pa/m,
≥ 100× softer (``covering_stiffness_ratio``; tested), so the covering is "virtually rigid
relative to the soft tissues" as the paper says. The compression is not limited by
augmented-Lagrangian passes (they are off for a compliant layer,
``fe_core.static_problem.StaticProblem.augment``: it is the covering's physics, not a constraint
violation). ``penetration_tol`` (10 % of the thickness, 0.15 mm) is the range where a linear
Winkler layer is a fair model; a state beyond it is flagged (``PreloadState.max_penetration_m``
against ``penetration_tol_m``; the pipeline logs it and writes both to summary.json as
``covering_compression_m`` / ``covering_compression_limit_m``). On the coarse finger the
compression is 0.16 / 0.27 / 0.38 mm at 15 / 30 / 50 N (bench/bench_preload.py), inside that
range; an incompressible neo-Hookean layer would be ~20 % stiffer than the linear law at 16 %.
Measured since (``bench/bench_covering_layer.py``, ``fe_core.covering_layer``): the covering
bonded to the handle and nearly incompressible (K = 2/D1 = 2 GPa) cannot thin locally the way
a layer with free lateral faces does; under the contact forces of the coarse 30 N state it
compresses 0.13 mm at most (9 % of t, inside the linear range), against the Winkler law's
0.41 mm, i.e. a uniform Winkler modulus ~11 μ_c instead of 3 μ_c. The preload keeps the
Winkler law: re-solved at 10.7 μ_c the state has the same strain to 0.03 % and moment scale
to 0.2 % (same bench), but the vibration model's resonances and peak T move 4–7 % (and
more with the layer itself in the vibration model, ``fe_core.linearise``).

Load control: the mean flexion, not the moment
----------------------------------------------
The moments stay in the fixed ratio r (Fig. 3) with the common scale s an *unknown*, and the
ramp prescribes the moment-weighted mean flexion ψ = Σ r_j φ_j / Σ r_j, the displacement
work-conjugate to the load pattern (``FlexionControl``: a bordered Newton system, as in
displacement-controlled / arc-length loading). Why: before and at first contact the finger
hangs on the 0.01 N·m/rad joint springs, and a moment increment swings it by ΔM/k into the
covering, so a moment-driven ramp does not converge past s ≈ 0.04 N·m. The contact
law is made C¹ (onset band) and the friction regularised (elastic slip δ), so Newton sees a
continuous tangent (``fe_core.contact``); the end faces rotate exactly
(``fe_core.finite_rotation``), since the grip flexes the joints by tenths of a radian.

HCT discs: the joint moments reach the bones through them in bending
-------------------------------------------------------------------
The moments act on the rigid end faces (the apices "constrained by the end surface of the
corresponding connective tissue/bony segment"), so each HCT disc carries its joint's moment to
its bone in bending, σ ≈ 4 M / (π r³) for a disc of radius r. With discs as wide as the bone
(r 3.5 mm at the PIP, ``FingerGeometry.hct_radius_fraction = 0``) the 4 MPa PIP disc cannot do
that: at 15 N (M_pip 0.24 N·m, σ ≈ 7 MPa) its principal stretches ran 0.29…3.1 and the single
layer of soft elements round its rim inverted (det F −0.34 at degree-4 points; 35 of the 92
soft elements with det F < 0.3 touched the PIP disc), and every ramp stalled at ~16 N.
The paper's HCT is "articular cartilage and ligament", and a finger's joints
fill most of its width, so the discs are widened into the soft tissue by default
(``hct_radius_fraction`` 0.6: r 6.8 mm at the PIP; the end faces widen with them). With them
the coarse finger (0.3:1:3) reaches 15 / 30 / 50 N in one ramp (bench/bench_preload.py); at
30 N 2 soft elements at the PIP rim have det F < 0.3 (min −0.08; with bone-wide discs 35 at
15 N), and the worst are now at the distal pad (−0.17), the next limiter (at 50 N soft det F reaches −0.54: its peak strains are flagged). A stiffer
bone-wide PIP disc (E 17.5 MPa, not the paper's) reached 30 N too but peaked at 42 N, where
the finger slides round the handle (a limit point of this moment ratio).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Mapping

import numpy as np
import scipy.sparse as sp

from lumped.params import PalmArmParams

from .. import joints as jt
from ..contact import PenaltyFrictionContactParams
from ..finite_rotation import FaceRotations
from ..geometry import SEGMENTS
from ..hyperelastic import ElementGroup, element_group, n_unknowns
from ..materials import LinearElastic, MooneyRivlin, long_term_ratio
from ..model import (REFERENCE_POINTS, CoveringSpringParams, JointParams, face_coupling,
                     joint_layout, joint_transform, skfem_mesh)
from ..static_problem import CylinderContact, StaticProblem
from .params import JOINT_ORDER, PreloadParams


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
    """``SkinP2`` of a finger mesh and its scalar P2 or CCR skfem basis (``points_m`` then has
    one entry per basis node, = DOF // 3).

    CCR (``fe_core.solid_element``): the skin facets also carry their face-bubble node at the
    centroid, which is a contact node too, for the reason the midpoints are: without contact it
    is free to sag into the handle (the trace of CCR on a face is P2 plus the cubic bubble). The
    areas are then the weights of the 7-point rule on those nodes (vertex A/20, midpoint 2A/15,
    centroid 9A/20: positive, exact for cubics on the face, so a uniform pressure gives the exact
    force and moment); ``facets`` splits the central sub-triangle at the centroid (for the
    node normals of the candidate search, not for the areas)."""
    pts1 = np.asarray(mesh.points, dtype=float)
    sm = basis.mesh
    nv, ne = sm.p.shape[1], sm.edges.shape[1]
    ccr = basis.N == nv + ne + sm.facets.shape[1] + sm.t.shape[1]
    if not (basis.N == nv + ne or ccr) or not np.array_equal(
            np.asarray(basis.nodal_dofs[0]), np.arange(nv)):
        raise RuntimeError("unexpected P2/CCR numbering: vertices first, then one DOF per edge")
    edges = np.sort(np.asarray(sm.edges), axis=0)
    edge_dof = np.asarray(basis.edge_dofs[0])
    lookup = {(int(a), int(b)): int(d) for a, b, d in zip(edges[0], edges[1], edge_dof)}
    pts = np.zeros((basis.N, 3))
    pts[:len(pts1)] = pts1
    pts[edge_dof] = 0.5 * (pts1[edges[0]] + pts1[edges[1]])
    f = np.asarray(mesh.skin_facets, dtype=np.int64)[:, :3]

    def mid(a, b):
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        return np.array([lookup[(int(x), int(y))] for x, y in zip(lo, hi)], dtype=np.int64)

    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
    if not ccr:
        sub = np.concatenate([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1),
                              np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)])
        return SkinP2(points_m=pts, facets=sub, areas_m2=jt.nodal_tributary_areas(pts, sub))
    from ..solid_element import facet_index
    fc = np.asarray(basis.facet_dofs[0])[facet_index(sm, f)]
    pts[np.asarray(basis.facet_dofs[0])] = np.asarray(sm.p)[:, np.asarray(sm.facets)].mean(
        axis=1).T
    pts[np.asarray(basis.interior_dofs[0])] = np.asarray(sm.p)[:, np.asarray(sm.t)].mean(
        axis=1).T
    sub = np.concatenate([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1),
                          np.stack([ca, bc, c], 1), np.stack([ab, bc, fc], 1),
                          np.stack([bc, ca, fc], 1), np.stack([ca, ab, fc], 1)])
    A = 0.5 * np.linalg.norm(np.cross(pts1[b] - pts1[a], pts1[c] - pts1[a]), axis=1)
    nodes = np.concatenate([a, b, c, ab, bc, ca, fc])
    w = np.concatenate([np.tile(A / 20.0, 3), np.tile(2.0 * A / 15.0, 3), 9.0 * A / 20.0])
    areas = np.bincount(nodes, weights=w, minlength=basis.N)
    return SkinP2(points_m=pts, facets=sub, areas_m2=areas)


def p2_node_segment(mesh, basis) -> np.ndarray:
    """(N_P2,) segment index (0 distal, 1 middle, 2 proximal) of every P2 node."""
    seg = np.zeros(basis.N, dtype=int)
    eldofs = np.asarray(basis.element_dofs).T
    seg[eldofs.ravel()] = np.repeat(np.asarray(mesh.element_segment), eldofs.shape[1])
    return seg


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
                             contact: CoveringSpringParams = CoveringSpringParams()) -> float:
    """ε_p / max(E_t / h_t): how much stiffer the covering is than the tissue under it."""
    eps_p, _ = covering_penalty(contact.layer(mesh.covering_thickness_m))
    return eps_p / tissue_foundation_stiffness(mesh, materials)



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

    def _extra_tangents(self) -> list:
        return [] if self.K_lump is None else [self.K_lump]

    def _forces(self, q, lf, need_tangent):
        R, K = super()._forces(q, lf, need_tangent)
        R = R + self.K_lump @ q
        if need_tangent and not self.fast_assembly:   # the fast path has it in its pattern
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
    contact sets (no moment-driven path converges). Prescribing the work-conjugate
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
        if getattr(K, "pattern_owner", None) is not None:   # fixed pattern
            return Rz, self._bordered(K)
        return Rz, sp.bmat([[K, self._border], [self._border.T, None]], format="csr")

    def _bordered(self, K):
        """[[K, −m], [−mᵀ, 0]] on a fixed pattern (the same entries as the ``sp.bmat`` of the
        reference path; the last diagonal entry is not stored): K's data is copied into
        precomputed positions, the border written once per pattern."""
        n = K.shape[0]
        memo = getattr(self, "_border_memo", None)
        if memo is None or memo[0] is not K.pattern_owner:
            from ..reduced_assembly import transpose_permutation
            idx = np.flatnonzero(self.m)
            has = np.zeros(n + 1, dtype=np.int64)
            has[idx] = 1
            cnt = np.concatenate([np.diff(K.indptr), [idx.size]]) + has
            indptr = np.concatenate([[0], np.cumsum(cnt)])
            rows = np.repeat(np.arange(n), np.diff(K.indptr))
            pos_old = np.arange(K.nnz) + (indptr[:-2] - K.indptr[:-1])[rows]
            pos_col = indptr[idx + 1] - 1
            pos_row = indptr[n] + np.arange(idx.size)
            indices = np.empty(indptr[-1], dtype=np.int32)
            indices[pos_old] = K.indices
            indices[pos_col] = n
            indices[pos_row] = idx
            indptr = indptr.astype(np.int32)
            perm = transpose_permutation(indptr, indices, n + 1)
            memo = (K.pattern_owner, None, indptr, indices, pos_old, pos_col, pos_row, idx, perm)
            self._border_memo = memo
        _, _, indptr, indices, pos_old, pos_col, pos_row, idx, perm = memo
        data = np.empty(indices.size)
        data[pos_old] = K.data
        data[pos_col] = -self.m[idx]
        data[pos_row] = -self.m[idx]
        Kz = sp.csr_matrix((data, indices, indptr), shape=(n + 1, n + 1))
        Kz.has_sorted_indices = True
        Kz.has_canonical_format = True
        Kz.transpose_permutation = perm
        Kz.pattern_owner = memo
        return Kz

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
    basis: object                      # scalar P2/CCR skfem basis (vector DOF = 3 node + c)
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
                  contact: CoveringSpringParams = CoveringSpringParams(),
                  params: PreloadParams = PreloadParams()) -> PreloadSetup:
    """Element groups (P2 or CCR, ``params.element``), reduction T, contact candidates and
    lumped springs of the grip.

    materials: group name → material for every group of the mesh (e.g.
    ``config.materials.as_dict()``); a 'covering' entry, if given, overrides ``contact``'s
    covering constants (``CoveringSpringParams.from_covering``).
    """
    from ..mesh import contact_candidates
    from ..solid_element import scalar_basis, static_intorder
    t0 = time.perf_counter()
    if "covering" in materials and isinstance(materials["covering"], MooneyRivlin):
        contact = CoveringSpringParams.from_covering(
            materials["covering"], normal_modulus_factor=contact.normal_modulus_factor,
            tangential_ratio=contact.tangential_ratio, thickness_m=contact.thickness_m)
    sm = skfem_mesh(mesh)
    basis = scalar_basis(sm, params.element, static_intorder(params.element))
    vbasis = scalar_basis(sm, params.element, 0, vector=True)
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
    cparams = PenaltyFrictionContactParams(radius_m=mesh.handle_radius_m + mesh.covering_thickness_m,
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




def _pressure_blocks(groups, soft_idx, n_fe: int, n_q: int, n_tot: int) -> np.ndarray:
    """(n_el, n_p) indices in q of each soft-tissue element's pressure unknowns (T is the
    identity on the pressures, which are the last n_tot − n_fe entries of q)."""
    off = n_q - (n_tot - n_fe) - n_fe
    blocks = [groups[i].pressure_dofs.reshape(len(groups[i].dofs), -1) + off for i in soft_idx]
    return np.concatenate(blocks) if blocks else np.zeros((0, 1), dtype=np.int64)
