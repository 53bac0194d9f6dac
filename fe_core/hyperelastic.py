"""Finite-strain solid elements: the element groups of the finger's solids and their internal
force, tangent and energy (total Lagrangian; P2 tetrahedra with an element pressure for the
nearly incompressible soft tissue).

The material-point laws they integrate (eq. 1 Mooney–Rivlin, St Venant–Kirchhoff, small
strain, and the complex-step tangent) are in ``fe_core.constitutive``.

Element formulation (why and what)
----------------------------------
Read as MPa⁻¹, Table 1's D1 = 0.001 gives K = 2/D1 = 2 GPa against μ ≈ 3.4 kPa: K/μ ≈ 6·10⁵,
nearly incompressible. Pure-displacement tetrahedra lock under that constraint (one volume
constraint per quadrature point). This module uses **P2 tetrahedra with an element-constant
pressure / dilatation** (three-field Hu–Washizu with p, θ constant per element). P2–P0 does
not lock here, but it is not uniformly inf–sup stable in 3-D: its discrete inf–sup constant
falls like h (0.67 → 0.13 on structured unit cubes n = 1…6, 0.28 → 0.16 on gmsh cubes) and
its element pressure jumps by O(1) between neighbours on the finger; the 3-D Crouzeix–Raviart
pair (P2 + face and cell bubbles, P1disc pressure) holds at ~0.34 (``fe_core.mixed_forms``,
``bench/bench_mixed_forms.py --inf-sup``; issue 20). Two equivalent ways to solve it:

``formulation="mean_dilatation"`` — p and θ eliminated exactly. Because eq. 1 is split into an
isochoric part (a function of F̄ = J^(-1/3) F, unchanged by F-bar-type modifications) and U(J),
the eliminated functional is a pure-displacement one::

    Π(u) = Σ_e [ ∫_e W_iso(F) dV + V_e U(θ_e) ],   θ_e(u) = (1/V_e) ∫_e J dV  (current/ref. volume)

    f_e = ∫ P_iso : ∇N dV + U'(θ) g_e,          g_e = ∫ cof F : ∇N dV   (= V_e ∂θ/∂u)
    K_e = ∫ ∇N : A_iso : ∇N dV + U''(θ)/V_e g_e ⊗ g_e
          + U'(θ) ∫ (1/J)(c_ai c_bk − c_bi c_ak) dV,   c_ai = (cof F)_iJ ∂N_a/∂X_J

Its tangent at an equilibrium is the one to linearise about (no extra unknowns), but Newton on
it converges only for strain increments of ~10⁻² at K/μ ~ 10⁵ (p = K (θ(u) − 1) amplifies the
quadratic remainder of θ by K).

``formulation="mixed_up"`` — the same discretisation with the element pressures kept as
unknowns (two-field perturbed Lagrangian, one p̂ per element appended to the vector; see
``_mixed_response``). Newton keeps p as the linearised multiplier, so it takes strain steps
of tens of per cent where the mean-dilatation form cuts back (tests/fe_core/test_nonlinear.py,
uniaxial compression). Use it for the preload; condensing its tangent per element gives exactly
the mean-dilatation tangent (tested).

``mixed_up`` with ``pressure_order=1`` (P2–P1disc): the pressure is linear in each element
and discontinuous between elements (four unknowns per element, still condensable element by
element), so the constraint is that the *best linear fit* of J − 1 over each element vanishes,
not only its mean. Why: P2–P0 leaves every zero-mean variation of J inside an element free of
bulk energy, and under the grip's ~100 kPa pressure the initial-stress term drives exactly such
modes (det F far from 1 inside soft elements whose mean J is 1:
``fe_core.preload.element_jacobian_range``, ``bench/diagnose_preload_modes.py``). The price:
on P2 tetrahedra div u is already linear and discontinuous, so (linearised) the P1disc
projection changes nothing and P2–P1disc *is* plain P2, which locks: cantilever 0.8707 for
both to 1e-6 (``tests/fe_core/test_mixed_forms.py``); on the distal segment at 1 kHz |u| 1.51
on coarse against full integration's 1.43 and P2–P0's 0.34, and still 2–4.5× off and moving
20–40 % per refinement on the finer presets (``bench/bench_mixed_forms.py``). It is kept as an
option (``[grip] soft_tissue_pressure``), not the default. The stable replacement (issue 20)
is the same ``pressure_order=1`` u–p group on the CCR basis (P2 + face and cell bubbles,
``fe_core.solid_element``; ``soft_tissue_pressure = "crouzeix_raviart"``, opt-in).

The pressure is p = U'(θ) (Pa, positive in tension). On P1 the element-constant pressure is
plain P1 (J is element-constant) and locks: a K/μ = 10⁵ cantilever reaches 1.6 % of the
incompressible beam deflection with P1, 87 % with plain P2 and 101.5 % with P2 + element
pressure (tests/fe_core/test_hyperelastic.py).

Linear elastic groups (bone, nail, hard connective tissue) use St Venant–Kirchhoff by default
(W = λ/2 (tr E)² + μ E:E, E = ½(C − I)): it is linear elasticity at small strain but frame
invariant, so the rigid rotations of the phalanges under the joint moments produce no spurious
stress (small strain would give σ ≈ E (1 − cos φ), tens of MPa for a 10° rotation of bone).
``kinematics="small_strain"`` is available for linear checks.

DOF convention: a scalar skfem basis (P1 or P2) numbers nodes; vector DOF = 3·node + component,
which is the ordering of ``skfem.ElementVector(ElementTetP2())``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np
import scipy.sparse as sp

from .constitutive import (complex_step_tangent, cof3, det3, mr_energy, mr_iso_energy,
                           mr_iso_stress, mr_iso_tangent, mr_stress, mr_tangent,
                           small_strain_energy, small_strain_stress, svk_energy, svk_stress,
                           vol_d2U, vol_dU, vol_energy)
from .materials import LinearElastic, MooneyRivlin

__all__ = [
    "ElementInversionError", "ElementGroup", "GroupResponse", "element_group", "group_response",
    "assemble_internal", "deformation_gradient", "n_unknowns", "equilibrium_pressure",
    "condensed_response", "mean_pressure",
]


class ElementInversionError(ArithmeticError):
    """An element (or a quadrature point) reached det F ≤ 0: the state is inadmissible.

    The Newton solver (``fe_core.nonlinear``) catches this and cuts the load step back.
    """


# ----------------------------------------------------------------------------------------------
# Element groups
# ----------------------------------------------------------------------------------------------

Formulation = Literal["mixed_up", "mean_dilatation", "displacement"]
Kinematics = Literal["svk", "small_strain"]


@dataclass(frozen=True)
class ElementGroup:
    """A set of elements sharing one material, in a total-Lagrangian description.

    dofs    (E, 3·n_loc) int   global vector DOFs, local order 3·a + component
    grad    (E, Q, n_loc, 3)   reference-configuration shape-function gradients ∂N_a/∂X_J (1/m)
    weights (E, Q)             quadrature weight × reference Jacobian (m³)
    """
    dofs: np.ndarray
    grad: np.ndarray
    weights: np.ndarray
    material: MooneyRivlin | LinearElastic
    formulation: Formulation = "mean_dilatation"
    kinematics: Kinematics = "svk"
    name: str = ""
    pressure_dofs: np.ndarray | None = None   # (E,) or (E, n_p) global indices of p̂ ("mixed_up")
    pressure_scale: np.ndarray | None = None  # (E,) κ_e (Pa/m): p = κ_e p̂
    # (Q, n_p) pressure shape functions ψ_k at the quadrature points (same reference points in
    # every element): (Q, 1) ones for the element-constant pressure, the four barycentric
    # coordinates for the linear discontinuous one. None ≡ element-constant.
    pressure_basis: np.ndarray | None = None

    def __post_init__(self):
        if isinstance(self.material, LinearElastic) and self.formulation != "displacement":
            raise ValueError("linear elastic groups use formulation='displacement'")
        if self.formulation == "mixed_up" and (self.pressure_dofs is None
                                               or self.pressure_scale is None):
            raise ValueError("formulation='mixed_up' needs pressure_dofs and pressure_scale")
        if not isinstance(self.material, (LinearElastic, MooneyRivlin)):
            raise TypeError(f"unsupported material {type(self.material).__name__}")
        if self.formulation == "mixed_up":
            n_p = self.pressure_shape.shape[1]
            pd = self.pressure_dofs.reshape(len(self.dofs), -1)
            if pd.shape[1] != n_p or self.pressure_shape.shape[0] != self.grad.shape[1]:
                raise ValueError(f"pressure dofs {self.pressure_dofs.shape} and pressure basis "
                                 f"{self.pressure_shape.shape} do not match "
                                 f"{self.grad.shape[1]} quadrature points")

    @property
    def pressure_shape(self) -> np.ndarray:
        """(Q, n_p) pressure shape functions at the quadrature points."""
        if self.pressure_basis is None:
            return np.ones((self.grad.shape[1], 1))
        return self.pressure_basis

    @property
    def pressure_order(self) -> int:
        """0: element-constant pressure (P2–P0); 1: linear discontinuous (P2–P1disc)."""
        return 0 if self.pressure_shape.shape[1] == 1 else 1


def element_group(basis, material, elements: np.ndarray | None = None,
                  formulation: Formulation | None = None, kinematics: Kinematics = "svk",
                  name: str = "", pressure_dof_offset: int | None = None,
                  pressure_order: int = 0) -> ElementGroup:
    """Build an ElementGroup from a *scalar* skfem ``Basis`` (ElementTetP1, ElementTetP2 or
    ElementTetCCR: with ``pressure_order=1`` the last is the inf–sup stable 3-D
    Crouzeix–Raviart soft tissue, ``fe_core.solid_element``; its basis needs intorder 6).

    ``elements`` selects a subset of the basis' elements (e.g. one material group). The default
    formulation is mean dilatation for Mooney–Rivlin and displacement for linear elastic.
    ``formulation="mixed_up"`` appends one pressure unknown per element at global indices
    ``pressure_dof_offset + arange(E)`` (by default right after the 3·N displacement DOFs; pass
    the running offset when several mixed groups share one vector). ``pressure_order=1`` makes
    that pressure linear and discontinuous (four unknowns per element, ordered element by
    element; see the module docstring for why).
    """
    if pressure_order not in (0, 1):
        raise ValueError(f"pressure_order = {pressure_order}: 0 (element-constant) or 1 "
                         "(linear discontinuous)")
    if formulation is None:
        formulation = "mean_dilatation" if isinstance(material, MooneyRivlin) else "displacement"
    sel = slice(None) if elements is None else np.asarray(elements)
    nodes = basis.element_dofs.T[sel]                               # (E, n_loc)
    grad = np.stack([b[0].grad for b in basis.basis], axis=0)        # (n_loc, 3, E, Q)
    grad = np.transpose(grad, (2, 3, 0, 1))[sel]                     # (E, Q, n_loc, 3)
    weights = np.asarray(basis.dx)[sel]
    dofs = (3 * nodes[:, :, None] + np.arange(3)).reshape(len(nodes), -1)
    pdofs = kappa = pbasis = None
    if formulation == "mixed_up":
        off = 3 * basis.N if pressure_dof_offset is None else int(pressure_dof_offset)
        if pressure_order == 0:
            pdofs = off + np.arange(len(nodes))
        else:
            # ψ_k = barycentric coordinates of the reference quadrature points: the P1 hat
            # functions of the element's vertices, here not shared between elements
            X = np.asarray(basis.X)                                  # (3, Q) reference coords
            pbasis = np.ascontiguousarray(np.vstack([1.0 - X.sum(axis=0), X]).T)   # (Q, 4)
            pdofs = off + np.arange(4 * len(nodes)).reshape(-1, 4)
        # κ_e = μ / h_e makes p̂ a length and the pressure rows/columns N and N/m, the units
        # and magnitude of the displacement block: the residual norm and the LU pivoting
        # then treat both fields alike
        mu0 = 2.0 * (material.C10_Pa + material.C01_Pa)
        kappa = mu0 / np.cbrt(weights.sum(axis=1))
    return ElementGroup(dofs=dofs, grad=np.ascontiguousarray(grad),
                        weights=np.ascontiguousarray(weights), material=material,
                        formulation=formulation, kinematics=kinematics, name=name,
                        pressure_dofs=pdofs, pressure_scale=kappa, pressure_basis=pbasis)


def n_unknowns(basis, groups: Sequence[ElementGroup]) -> int:
    """Length of the global vector: 3·N displacement DOFs plus all pressure unknowns."""
    n = 3 * basis.N
    for g in groups:
        if g.pressure_dofs is not None and len(g.pressure_dofs):
            n = max(n, int(g.pressure_dofs.max()) + 1)
    return n


def _vol_strain_of_pressure(p, mat: MooneyRivlin, iters: int = 30):
    """d = θ − 1 solving U'(1 + d) = 2d/D1 + 4d³/D2 = p (monotone, unique); Newton from p D1/2."""
    d = 0.5 * p * mat.D1_per_Pa
    for _ in range(iters):
        r = vol_dU(1.0 + d, mat) - p
        d = d - r / vol_d2U(1.0 + d, mat)
        if np.all(np.abs(r) <= 1e-13 * (np.abs(p) + 2.0 / mat.D1_per_Pa * 1e-12)):
            break
    return d


def deformation_gradient(group: ElementGroup, u: np.ndarray) -> np.ndarray:
    """F = I + Σ_a u_a ⊗ ∇N_a at every quadrature point, shape (E, Q, 3, 3)."""
    uloc = np.asarray(u)[group.dofs].reshape(len(group.dofs), -1, 3)  # (E, n_loc, 3)
    return np.eye(3) + np.einsum("eai,eqaJ->eqiJ", uloc, group.grad, optimize=True)


@dataclass(frozen=True)
class GroupResponse:
    """Energy (J), internal force (N, global length) and tangent (N/m, csr) of one group.

    ``tangent = tangent_iso + tangent_vol`` for Mooney–Rivlin groups when requested with
    ``split=True`` (the split the linearised viscoelastic model needs; None otherwise); for
    linear elastic groups ``tangent_iso`` is the tangent and ``tangent_vol`` None.
    """
    energy: float
    force: np.ndarray
    tangent: sp.csr_matrix | None
    tangent_iso: sp.csr_matrix | None
    tangent_vol: sp.csr_matrix | None
    min_J: float
    pressure: np.ndarray | None  # (E,) element pressure p = U'(θ) (Pa), mean dilatation only


def _scatter_vec(dofs, floc, ndof):
    return np.bincount(dofs.ravel(), weights=floc.reshape(-1), minlength=ndof)


def _scatter_mat(dofs, Kloc, ndof):
    E, n = dofs.shape
    rows = np.broadcast_to(dofs[:, :, None], (E, n, n)).ravel()
    cols = np.broadcast_to(dofs[:, None, :], (E, n, n)).ravel()
    return sp.csr_matrix((Kloc.reshape(-1), (rows, cols)), shape=(ndof, ndof))


def _stiffness(group, A, w):
    """K_loc[e, a i, b k] = Σ_q w A_iJkL ∂N_a/∂X_J ∂N_b/∂X_L."""
    AG = np.einsum("eqiJkL,eqbL->eqiJbk", A, group.grad, optimize=True)
    K = np.einsum("eq,eqaJ,eqiJbk->eaibk", w, group.grad, AG, optimize=True)
    E, n = group.dofs.shape
    return K.reshape(E, n, n)


def checked_deformation(group: ElementGroup, u: np.ndarray):
    """(F, det F, min det F) at the group's quadrature points; ElementInversionError if det F
    ≤ 0 (or not finite) anywhere."""
    F = deformation_gradient(group, u)
    J = det3(F)
    min_J = float(J.min()) if J.size else 1.0
    if not np.all(J > 0) or not np.all(np.isfinite(J)):
        raise ElementInversionError(
            f"group {group.name!r}: {int(np.sum(~(J > 0)))} quadrature points with det F ≤ 0 "
            f"(min {min_J:.3g})")
    return F, J, min_J


def group_response(group: ElementGroup, u: np.ndarray, need_tangent: bool = True,
                   split: bool = False) -> GroupResponse:
    """Energy, internal force f = ∂Π/∂u and tangent K = ∂²Π/∂u² of one group at displacement u.

    ``split=True`` also returns the isochoric and volumetric tangents separately (one more
    sparse assembly, so off by default).

    Raises ElementInversionError if det F ≤ 0 at a quadrature point (or θ_e ≤ 0).
    """
    ndof = len(u)
    F, J, min_J = checked_deformation(group, u)
    w = group.weights
    mat = group.material
    E, n = group.dofs.shape
    K_iso = K_vol = K = None
    pressure = None
    if isinstance(mat, LinearElastic):
        if group.kinematics == "svk":
            W, P = svk_energy(F, mat), svk_stress(F, mat)
            fA = (lambda G: svk_stress(G, mat))
        else:
            W, P = small_strain_energy(F, mat), small_strain_stress(F, mat)
            fA = (lambda G: small_strain_stress(G, mat))
        energy = float(np.sum(w * W))
        floc = np.einsum("eq,eqiJ,eqaJ->eai", w, P, group.grad, optimize=True)
        if need_tangent:
            K = _scatter_mat(group.dofs, _stiffness(group, complex_step_tangent(fA, F), w), ndof)
        return GroupResponse(energy, _scatter_vec(group.dofs, floc, ndof), K, K, None, min_J,
                             None)

    if group.formulation == "mixed_up":
        return _mixed_response(group, u, F, J, min_J, need_tangent, split)

    if group.formulation == "displacement":
        W = mr_energy(F, mat)
        P = mr_stress(F, mat)
        energy = float(np.sum(w * W))
        floc = np.einsum("eq,eqiJ,eqaJ->eai", w, P, group.grad, optimize=True)
        if need_tangent:
            K = _scatter_mat(group.dofs, _stiffness(group, mr_tangent(F, mat), w), ndof)
        return GroupResponse(energy, _scatter_vec(group.dofs, floc, ndof), K, None, None,
                             min_J, None)

    # mean dilatation: Π_e = ∫ W_iso dV + V_e U(θ_e)
    V = w.sum(axis=1)                                   # (E,) reference volume
    theta = np.sum(w * J, axis=1) / V                   # (E,) current / reference volume
    if not np.all(theta > 0):
        raise ElementInversionError(f"group {group.name!r}: element volume ratio θ ≤ 0")
    Up, Upp = vol_dU(theta, mat), vol_d2U(theta, mat)
    cof = cof3(F)
    c = np.einsum("eqiJ,eqaJ->eqai", cof, group.grad, optimize=True)   # (E, Q, n_loc, 3)
    g = np.einsum("eq,eqai->eai", w, c)                                 # V_e ∂θ/∂u
    P_iso = mr_iso_stress(F, mat)
    energy = float(np.sum(w * mr_iso_energy(F, mat)) + np.sum(V * vol_energy(theta, mat)))
    floc = (np.einsum("eq,eqiJ,eqaJ->eai", w, P_iso, group.grad, optimize=True)
            + Up[:, None, None] * g)
    pressure = Up
    if need_tangent:
        Kiso_loc = _stiffness(group, mr_iso_tangent(F, mat), w)
        gf = g.reshape(E, n)
        # geometric volumetric term U'(θ) ∫ (1/J)(c_ai c_bk − c_bi c_ak) dV
        wJ = w / J
        H = (np.einsum("eq,eqai,eqbk->eaibk", wJ, c, c, optimize=True)
             - np.einsum("eq,eqbi,eqak->eaibk", wJ, c, c, optimize=True)).reshape(E, n, n)
        Kvol_loc = (Upp / V)[:, None, None] * gf[:, :, None] * gf[:, None, :] \
            + Up[:, None, None] * H
        K = _scatter_mat(group.dofs, Kiso_loc + Kvol_loc, ndof)
        if split:
            K_iso = _scatter_mat(group.dofs, Kiso_loc, ndof)
            K_vol = _scatter_mat(group.dofs, Kvol_loc, ndof)
    return GroupResponse(energy, _scatter_vec(group.dofs, floc, ndof), K, K_iso, K_vol, min_J,
                         pressure)


def _mixed_local(group, u_disp, F, J, p_e, need_tangent, iso_tangent=mr_iso_tangent):
    """Element-local pieces of the u–p functional at displacement F(u) and pressures p_e
    (E, n_p) in Pa (unscaled). Returns energy, fu (E, n), fp (E, n_p) in Pa·m³ (= ∂Π/∂p),
    and if ``need_tangent`` Kiso (E, n, n), Kgeo (E, n, n) = ∫ p (1/J)(c c − c c) dV,
    Gup (E, n, n_p) = ∂fu/∂p, Kpp (E, n_p, n_p) = ∂fp/∂p."""
    mat = group.material
    w = group.weights
    E, n = group.dofs.shape
    psi = group.pressure_shape                           # (Q, n_p)
    pq = p_e @ psi.T                                     # (E, Q) pressure at quad points
    d = _vol_strain_of_pressure(pq, mat)
    Ustar = pq * d - vol_energy(1.0 + d, mat)
    cof = cof3(F)
    c = np.einsum("eqiJ,eqaJ->eqai", cof, group.grad, optimize=True).reshape(E, -1, n)
    P_iso = mr_iso_stress(F, mat)
    energy = float(np.sum(w * mr_iso_energy(F, mat)) + np.sum(w * (pq * (J - 1.0) - Ustar)))
    fu = np.einsum("eq,eqiJ,eqaJ->eai", w, P_iso, group.grad, optimize=True).reshape(E, n) \
        + np.einsum("eq,eqa->ea", w * pq, c)
    fp = np.einsum("eq,qk->ek", w * (J - 1.0 - d), psi)
    if not need_tangent:
        return energy, fu, fp, None, None, None, None
    Kiso = _stiffness(group, iso_tangent(F, mat), w)
    c4 = c.reshape(E, -1, n // 3, 3)
    wpJ = w * pq / J
    Kgeo = (np.einsum("eq,eqai,eqbk->eaibk", wpJ, c4, c4, optimize=True)
            - np.einsum("eq,eqbi,eqak->eaibk", wpJ, c4, c4, optimize=True)).reshape(E, n, n)
    Gup = np.einsum("eq,eqa,qk->eak", w, c, psi, optimize=True)
    Kpp = -np.einsum("eq,qk,ql->ekl", w / vol_d2U(1.0 + d, mat), psi, psi, optimize=True)
    return energy, fu, fp, Kiso, Kgeo, Gup, Kpp


def _mixed_response(group, u, F, J, min_J, need_tangent, split=False):
    """Two-field u–p (element-wise pressure field p(X) = Σ_k ψ_k p_k) of the split energy
    (perturbed Lagrangian)::

        Π(u, p) = Σ_e [ ∫ W_iso dV + ∫ ( p (J − 1) − U*(p) ) dV ],
        U*(p) = p d − U(1 + d) with U'(1 + d) = p      (Legendre transform of U)

    Stationarity in p: ∫ ψ_k (J − 1 − d(p)) dV = 0, the dilatation J − 1 projected on the
    pressure space (its element mean for P0, its best linear fit for P1disc). For P0 the
    converged u equals the mean-dilatation solution and the condensed tangent (K_uu − K_up
    K_pp⁻¹ K_pu per element) equals its tangent. Newton on (u, p) keeps p as the linearised
    constraint multiplier instead of K (θ(u) − 1), whose quadratic remainder, multiplied by
    K/μ ~ 10⁵, shrinks the convergence radius of the pure-displacement Newton to strain
    increments of ~10⁻².
    Unknowns p̂ = p / κ_e; residual rows κ_e ∂Π/∂p_k (N), tangent blocks K_up = κ ∂fu/∂p,
    K_pp = κ² ∂fp/∂p (= −κ² V_e / U''(θ) for P0).
    """
    ndof = len(u)
    E, n = group.dofs.shape
    kap = group.pressure_scale
    pdofs = group.pressure_dofs.reshape(E, -1)
    n_p = pdofs.shape[1]
    p_e = kap[:, None] * np.asarray(u)[pdofs]
    energy, fu, fp, Kiso_loc, Kgeo, Gup, Kpp = _mixed_local(group, u, F, J, p_e, need_tangent)
    dofs = np.concatenate([group.dofs, pdofs], axis=1)
    f = _scatter_vec(dofs, np.concatenate([fu, kap[:, None] * fp], axis=1), ndof)
    K = K_iso = K_vol = None
    if need_tangent:
        Kl = np.zeros((E, n + n_p, n + n_p))
        Kl[:, :n, :n] = Kgeo
        Kl[:, :n, n:] = kap[:, None, None] * Gup
        Kl[:, n:, :n] = np.swapaxes(Kl[:, :n, n:], 1, 2)
        Kl[:, n:, n:] = kap[:, None, None] ** 2 * Kpp
        if split:
            K_vol = _scatter_mat(dofs, Kl, ndof)
            K_iso = _scatter_mat(group.dofs, Kiso_loc, ndof)
        Kl[:, :n, :n] += Kiso_loc
        K = _scatter_mat(dofs, Kl, ndof)
    return GroupResponse(energy, f, K, K_iso, K_vol, min_J, mean_pressure(group, p_e))


def mean_pressure(group, p_e):
    """(E,) element-mean pressure (Pa) from the (E, n_p) pressure coefficients."""
    w = group.weights
    return np.einsum("eq,ek,qk->e", w, p_e, group.pressure_shape) / w.sum(axis=1)


def equilibrium_pressure(group: ElementGroup, u: np.ndarray, iters: int = 30) -> np.ndarray:
    """(E, n_p) pressures (Pa) that make a mixed group stationary in p at displacement u:
    ∫ ψ_k (J − 1 − d(p)) dV = 0 element by element (Newton; linear in p up to the D2 term).
    These are the pressures of any equilibrium of the u–p problem, so a state can be stored
    and linearised by its displacement alone."""
    F = deformation_gradient(group, u)
    J = det3(F)
    E = len(group.dofs)
    psi = group.pressure_shape
    n_p = psi.shape[1]
    mat = group.material
    w = group.weights
    # first guess from the quadratic part of U: d = p D1 / 2
    M = np.einsum("eq,qk,ql->ekl", w, psi, psi)
    p = np.linalg.solve(M, np.einsum("eq,qk->ek", w * (J - 1.0), psi)[..., None])[..., 0] \
        * (2.0 / mat.D1_per_Pa)
    for _ in range(iters):
        pq = p @ psi.T
        d = _vol_strain_of_pressure(pq, mat)
        r = np.einsum("eq,qk->ek", w * (J - 1.0 - d), psi)
        Kpp = -np.einsum("eq,qk,ql->ekl", w / vol_d2U(1.0 + d, mat), psi, psi)
        dp = np.linalg.solve(Kpp, r[..., None])[..., 0]
        p = p - dp
        if np.all(np.abs(dp) <= 1e-12 * (np.abs(p) + 1.0)):
            break
    return p.reshape(E, n_p)


def condensed_response(group: ElementGroup, u: np.ndarray, split: bool = True
                       ) -> GroupResponse:
    """A ``mixed_up`` group with its pressures eliminated element by element at displacement u
    (length 3·N or longer; only the displacement DOFs are read): p from
    ``equilibrium_pressure``, tangent K_uu − K_up K_pp⁻¹ K_pu on the displacement DOFs, split
    into the isochoric part and the volumetric part (pressure geometric term + condensed
    constraint). For P0 this is exactly the ``mean_dilatation`` response (tested). Used to
    linearise a preloaded state in the discretisation it was solved in."""
    if group.formulation != "mixed_up":
        raise ValueError(f"group {group.name!r} is {group.formulation!r}, not 'mixed_up'")
    ndof = len(u)
    F = deformation_gradient(group, u)
    J = det3(F)
    min_J = float(J.min()) if J.size else 1.0
    if not np.all(J > 0):
        raise ElementInversionError(f"group {group.name!r}: det F ≤ 0 (min {min_J:.3g})")
    p_e = equilibrium_pressure(group, u)
    energy, fu, fp, Kiso, Kgeo, Gup, Kpp = _mixed_local(group, u, F, J, p_e, True)
    Kc = Kgeo - Gup @ np.linalg.solve(Kpp, np.swapaxes(Gup, 1, 2))
    K_iso = _scatter_mat(group.dofs, Kiso, ndof)
    K_vol = _scatter_mat(group.dofs, Kc, ndof)
    return GroupResponse(energy, _scatter_vec(group.dofs, fu, ndof), K_iso + K_vol,
                         K_iso if split else None, K_vol if split else None, min_J,
                         mean_pressure(group, p_e))



def assemble_internal(groups: Sequence[ElementGroup], u: np.ndarray, need_tangent: bool = True
                      ) -> tuple[float, np.ndarray, sp.csr_matrix | None]:
    """Total energy Π (J), internal force ∂Π/∂u (N) and tangent (N/m) over several groups."""
    u = np.asarray(u, dtype=float)
    energy, f = 0.0, np.zeros(len(u))
    K = sp.csr_matrix((len(u), len(u))) if need_tangent else None
    for grp in groups:
        r = group_response(grp, u, need_tangent)
        energy += r.energy
        f += r.force
        if need_tangent:
            K = K + r.tangent
    return energy, f, (K.tocsr() if need_tangent else None)
