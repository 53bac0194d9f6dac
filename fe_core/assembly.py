"""scikit-fem assembly of mass, split stiffness and Rayleigh damping per material group.

Small-strain (linearised) elasticity on a tetrahedral mesh with P1 or P2 vector elements. The
stiffness of each group is split into its volumetric and deviatoric parts::

    K_vol,g = ∫_g K_g (div u)(div v) dV                          (K_g bulk modulus, Pa)
    K_dev,g = ∫_g 2 μ_g dev ε(u) : dev ε(v) dV,  dev ε = ε − (tr ε / 3) I   (μ_g shear, Pa)

so that K_vol,g + K_dev,g = ∫ λ (div u)(div v) + 2 μ ε(u):ε(v) (λ = K − 2μ/3), and the
frequency-dependent stiffness of the paper's Prony-viscoelastic soft tissue (deviatoric only,
section 2.2) is a weighted sum of stored real matrices::

    K(ω) = K_elastic + K_vol + Σ_g w_g(ω) K_dev,g          (w_g from fe_core.materials)

``K_elastic`` holds every frequency-independent part (linear-elastic groups, and the deviatoric
part of Mooney–Rivlin groups without a Prony series); ``K_vol`` the volumetric part of all
Mooney–Rivlin groups (the paper neglects volumetric viscoelasticity); ``K_dev[g]`` the deviatoric
part of each viscoelastic group at its reference shear modulus μ = 2 (C10 + C01).

Rayleigh damping (eq. 6) per group: C = Σ_g (α_g M_g + β_g K_g) with K_g = K_vol,g + K_dev,g
the group's *real reference* stiffness — for Mooney–Rivlin groups that is the stiffness at the
constants as given, i.e. the long-term (relaxed) stiffness under the default ``'long_term'``
convention, not the complex dynamic one (ABAQUS forms βK from the elastic base-state
stiffness). Note β_distal = 0.012 s/rad times a 2 GPa bulk term is very heavy volumetric
damping; ``rayleigh_volumetric=False`` applies β to the deviatoric part only.

Quadrature: mass exactly (P1 u·v is quadratic → intorder 2; P2 → 4), stiffness with the
minimal exact rule (P1 strains are constant → 1 point, measured 5× faster than the default;
P2 strains are linear → intorder 2). ``volumetric='mean'`` integrates K_vol with one point:
for P2, div u is linear on a tet so its centroid value is its element mean, and this is exactly
the P2–P0 mixed (u–p) formulation with the pressure condensed — locking-free for the nearly
incompressible tissue (K/μ ≈ 6e5 when D1 = 1e-9 Pa⁻¹), whereas the full rule locks. For P1
both options coincide (and P1 tets lock).

All matrices of an ``AssembledFE`` are CSR on one common sparsity pattern (explicit zeros
kept), so K(ω) + iωC − ω²M can be formed by combining data arrays. Units: M kg, K N/m,
C N·s/m (per DOF, DOFs in m).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Literal, Mapping, Sequence

import numpy as np
import scipy.sparse as sp
from skfem import (Basis, BilinearForm, ElementTetCCR, ElementTetP1, ElementTetP2, ElementVector,
                   MeshTet, asm)
from skfem.helpers import ddot, div, dot, sym_grad

from . import materials as mat
from .solvers import common_pattern

Material = mat.LinearElastic | mat.MooneyRivlin


# ----------------------------------------------------------------------------------------------
# Unit-coefficient forms (coefficients are constant per group and applied as scalars)
# ----------------------------------------------------------------------------------------------

@BilinearForm
def unit_mass(u, v, w):
    """∫ u·v dV (multiply by ρ)."""
    return dot(u, v)


@BilinearForm
def unit_volumetric(u, v, w):
    """∫ (div u)(div v) dV (multiply by the bulk modulus K)."""
    return div(u) * div(v)


@BilinearForm
def unit_deviatoric(u, v, w):
    """∫ 2 dev ε(u) : dev ε(v) dV (multiply by μ); dev ε(u):dev ε(v) = ε(u):ε(v) − div u div v / 3."""
    return 2.0 * (ddot(sym_grad(u), sym_grad(v)) - div(u) * div(v) / 3.0)


def element(order: int | str) -> ElementVector:
    """Vector element on tets: order 1 → P1 (4 nodes), 2 → P2 (10 nodes), 'ccr' → the 3-D
    Crouzeix–Raviart element (P2 + face and cell bubbles, 15 nodes, ``fe_core.solid_element``)."""
    if order == 1:
        return ElementVector(ElementTetP1())
    if order == 2:
        return ElementVector(ElementTetP2())
    if order == "ccr":
        return ElementVector(ElementTetCCR())
    raise ValueError(f"element order must be 1, 2 or 'ccr', got {order!r}")


def quadrature_orders(order: int | str) -> dict[str, int]:
    """Minimal exact quadrature orders (polynomial degree integrated exactly) per form. CCR is
    quartic (cell bubble), its gradients cubic: mass 8, stiffness 6; 'p1disc' (ψ div u) 4."""
    if order == "ccr":
        return {"mass": 8, "stiffness": 6, "volumetric_mean": 0, "p1disc": 4}
    return {"mass": 2 * order, "stiffness": 2 * (order - 1), "volumetric_mean": 0,
            "p1disc": 2}


# ----------------------------------------------------------------------------------------------
# Results
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class GroupParts:
    """One material group's matrices (real, full n_dof size, own sparse pattern)."""
    name: str
    material: Material
    n_elements: int
    bulk_Pa: float
    shear_Pa: float
    density_kg_m3: float
    M: sp.csr_matrix
    K_vol: sp.csr_matrix
    K_dev: sp.csr_matrix
    C: sp.csr_matrix  # α M + β K (or β K_dev only, see rayleigh_volumetric)

    @property
    def K(self) -> sp.csr_matrix:
        """Real reference stiffness K_vol + K_dev of the group."""
        return (self.K_vol + self.K_dev).tocsr()

    @property
    def viscoelastic(self) -> bool:
        return mat.is_viscoelastic(self.material)


@dataclass(frozen=True)
class AssembledFE:
    """Assembled linear FE operators of a tet mesh (see the module docstring)."""
    basis: object  # skfem CellBasis on all elements (mass quadrature): dofs, doflocs, interpolation
    order: int
    n_dof: int
    M: sp.csr_matrix
    K_elastic: sp.csr_matrix
    K_vol: sp.csr_matrix
    K_dev: dict[str, sp.csr_matrix]  # viscoelastic groups only
    weights: dict[str, Callable[[np.ndarray], np.ndarray]]  # same keys as K_dev
    C_rayleigh: sp.csr_matrix
    groups: dict[str, GroupParts]
    volumetric: str = "full"
    timings_s: dict = field(default_factory=dict)

    @property
    def K_reference(self) -> sp.csr_matrix:
        """Real stiffness at the reference moduli: K_elastic + K_vol + Σ K_dev,g (K(ω) with w ≡ 1)."""
        K = self.K_elastic + self.K_vol
        for Kg in self.K_dev.values():
            K = K + Kg
        return K.tocsr()

    def stiffness(self, omega: float) -> sp.csr_matrix:
        """Complex K(ω) = K_elastic + K_vol + Σ_g w_g(ω) K_dev,g (N/m)."""
        K = (self.K_elastic + self.K_vol).astype(complex)
        for g, Kg in self.K_dev.items():
            K = K + complex(np.asarray(self.weights[g](np.asarray(omega)))) * Kg
        return K.tocsr()

    def viscoelastic_terms(self) -> tuple[tuple[sp.csr_matrix, Callable], ...]:
        """``SecondOrderModel.K_visco`` entries: ((K_dev,g, w_g), ...)."""
        return tuple((self.K_dev[g], self.weights[g]) for g in self.K_dev)

    def node_dofs(self, nodes, components: Sequence[int] = (0, 1, 2)) -> np.ndarray:
        """DOF indices (len(nodes), len(components)) of mesh nodes; see ``node_dofs``."""
        return node_dofs(self.basis, nodes, components)


# ----------------------------------------------------------------------------------------------
# DOF helpers
# ----------------------------------------------------------------------------------------------

def node_dofs(basis, nodes, components: Sequence[int] = (0, 1, 2)) -> np.ndarray:
    """DOF indices of mesh nodes ``nodes`` (mesh point indices), shape (len(nodes), len(components)).

    Valid for P1 and P2: the vertex DOFs of a P2 basis are the mesh nodes, and scikit-fem's
    ``ElementVector`` orders each node's DOFs by component (``nodal_dofs[c, i]``). The P2
    edge-midpoint DOFs are not included: to prescribe a value on a surface, use
    ``facet_dofs`` / ``dofs_on_node_set`` (setting only the nodal DOFs of a P2 facet leaves its
    edge DOFs free — measured 8–22 % errors on a base-excited cantilever).
    """
    nodes = np.asarray(nodes, dtype=np.int64)
    comps = np.asarray(components, dtype=np.int64)
    return basis.nodal_dofs[comps][:, nodes].T


def dof_components(basis) -> np.ndarray:
    """Displacement component (0, 1, 2) of every DOF, shape (n_dof,)."""
    comp = np.empty(basis.N, dtype=np.int64)
    for arr in (basis.nodal_dofs, basis.facet_dofs, basis.edge_dofs, basis.interior_dofs):
        if arr.size:
            # ElementVector interleaves components: rows u^1, u^2, u^3, u^1, ...
            comp[arr] = (np.arange(arr.shape[0]) % 3)[:, None]
    return comp


def facet_dofs(basis, facets) -> np.ndarray:
    """All DOFs (vertex, edge and face) of the given facet indices, sorted."""
    return np.unique(basis.get_dofs(np.asarray(facets, dtype=np.int64)).all())


def dofs_on_node_set(basis, nodes, boundary_only: bool = True) -> np.ndarray:
    """All DOFs on the surface patch spanned by a node set (e.g. a joint end face).

    Takes the facets whose three vertices all belong to ``nodes`` (boundary facets only by
    default) and returns their DOFs — for P2 this includes the edge-midpoint DOFs — plus the
    nodal DOFs of the nodes themselves (so isolated nodes are not lost). Sorted, unique.
    """
    mesh = basis.mesh
    nodes = np.unique(np.asarray(nodes, dtype=np.int64))
    inset = np.zeros(mesh.nvertices, dtype=bool)
    inset[nodes] = True
    cand = mesh.boundary_facets() if boundary_only else np.arange(mesh.facets.shape[1])
    sel = cand[inset[mesh.facets[:, cand]].all(axis=0)]
    d = [node_dofs(basis, nodes).ravel()]
    if sel.size:
        d.append(basis.get_dofs(sel).all())
    return np.unique(np.concatenate(d))


# ----------------------------------------------------------------------------------------------
# Assembly
# ----------------------------------------------------------------------------------------------

def _group_basis(mesh, elem, idx, intorder, dofs):
    # sharing ``dofs`` guarantees the global numbering of the full basis; doflocs are not needed
    return Basis(mesh, elem, elements=idx, intorder=intorder, dofs=dofs, disable_doflocs=True)


def _p1disc_volumetric(mesh, elem, idx, basis, intorder: int = 2) -> sp.csr_matrix:
    """Σ_e G_eᵀ M_e⁻¹ G_e (multiply by K): ∫ (Π div u)(Π div v) dV with Π the L² projection
    on linear functions in each element (P2–P1disc with the pressure condensed), G_e[k, a] =
    ∫_e ψ_k div N_a, M_e[k, l] = ∫_e ψ_k ψ_l, ψ the element's barycentric coordinates. The
    small-strain limit of ``fe_core.hyperelastic``'s ``pressure_order=1`` (tested)."""
    # degree 2 (P2) / 4 (CCR): exact for ψ ψ and ψ div N
    bq = _group_basis(mesh, elem, idx, intorder, basis.dofs)
    X = np.asarray(bq.X)
    psi = np.vstack([1.0 - X.sum(axis=0), X])                    # (4, Q)
    dvg = np.stack([phi[0].grad[0, 0] + phi[0].grad[1, 1] + phi[0].grad[2, 2]
                    for phi in bq.basis])                        # (n_loc, E, Q)
    dx = np.asarray(bq.dx)                                       # (E, Q)
    G = np.einsum("eq,kq,aeq->eka", dx, psi, dvg, optimize=True)
    M = np.einsum("eq,kq,lq->ekl", dx, psi, psi, optimize=True)
    Kloc = np.einsum("eka,ekb->eab", G, np.linalg.solve(M, G), optimize=True)
    dofs = np.asarray(bq.element_dofs).T                         # (E, n_loc)
    E, n = dofs.shape
    rows = np.broadcast_to(dofs[:, :, None], (E, n, n)).ravel()
    cols = np.broadcast_to(dofs[:, None, :], (E, n, n)).ravel()
    return sp.csr_matrix((Kloc.ravel(), (rows, cols)), shape=(basis.N, basis.N))


def assemble(mesh: MeshTet,
             element_group: np.ndarray,
             group_names: Sequence[str],
             materials: Mapping[str, Material],
             order: int = 1,
             volumetric: Literal["full", "mean"] = "full",
             rayleigh_volumetric: bool = True) -> AssembledFE:
    """Assemble M, the split stiffness and Rayleigh damping of a tet mesh.

    Parameters
    ----------
    mesh : skfem.MeshTet (m).
    element_group : (n_elements,) int, index into ``group_names`` for each tet.
    group_names : names of the groups; each name present in the mesh needs a material.
    materials : group name -> ``LinearElastic`` or ``MooneyRivlin`` (SI).
    order : 1 (P1), 2 (P2) or 'ccr' (P2 + face and cell bubbles; with 'p1disc' the inf–sup
        stable Crouzeix–Raviart pair of the soft tissue, issue 20).
    volumetric : 'full' (exact ∫ K div u div v), 'mean' (one-point rule = P2–P0 mixed,
        locking-free for nearly incompressible groups; identical to 'full' for P1) or
        'p1disc' (Mooney–Rivlin groups with the linear discontinuous pressure of the preload,
        ``fe_core.hyperelastic`` ``pressure_order=1``; linear elastic groups as 'mean').
    rayleigh_volumetric : apply β to K_vol too (True, eq. 6 literally) or to K_dev only.
    """
    import time
    t0 = time.perf_counter()
    element_group = np.asarray(element_group, dtype=np.int64)
    if element_group.shape != (mesh.t.shape[1],):
        raise ValueError(f"element_group has shape {element_group.shape}, "
                         f"expected ({mesh.t.shape[1]},)")
    if volumetric not in ("full", "mean", "p1disc"):
        raise ValueError(f"volumetric must be 'full', 'mean' or 'p1disc', got {volumetric!r}")
    elem = element(order)
    q = quadrature_orders(order)
    basis = Basis(mesh, elem, intorder=q["mass"])
    n = basis.N

    present = np.unique(element_group)
    if present.min() < 0 or present.max() >= len(group_names):
        raise ValueError("element_group indices outside group_names")
    groups: dict[str, GroupParts] = {}
    timings = {"mass": 0.0, "stiffness": 0.0}
    for gi in present:
        name = group_names[gi]
        if name not in materials:
            raise KeyError(f"no material given for group {name!r}")
        m = materials[name]
        idx = np.nonzero(element_group == gi)[0]
        bulk, shear = mat.bulk_shear(m)
        rho = mat.density(m)
        ts = time.perf_counter()
        Mg = rho * asm(unit_mass, _group_basis(mesh, elem, idx, q["mass"], basis.dofs))
        tm = time.perf_counter()
        bk = _group_basis(mesh, elem, idx, q["stiffness"], basis.dofs)
        Kdev = shear * asm(unit_deviatoric, bk)
        if volumetric == "p1disc" and order != 1 and isinstance(m, mat.MooneyRivlin):
            Kvol = bulk * _p1disc_volumetric(mesh, elem, idx, basis, q["p1disc"])
        else:
            if volumetric in ("mean", "p1disc") and order != 1:
                bk = _group_basis(mesh, elem, idx, q["volumetric_mean"], basis.dofs)
            Kvol = bulk * asm(unit_volumetric, bk)
        timings["mass"] += tm - ts
        timings["stiffness"] += time.perf_counter() - tm
        r = m.rayleigh
        Cg = r.alpha_per_s * Mg + r.beta_s * (Kdev + Kvol if rayleigh_volumetric else Kdev)
        groups[name] = GroupParts(name, m, idx.size, bulk, shear, rho,
                                  Mg.tocsr(), Kvol.tocsr(), Kdev.tocsr(), sp.csr_matrix(Cg))

    zero = sp.csr_matrix((n, n))
    M = sum((g.M for g in groups.values()), zero)
    C = sum((g.C for g in groups.values()), zero)
    K_el = zero
    K_vol = zero
    K_dev, weights = {}, {}
    for g in groups.values():
        if isinstance(g.material, mat.MooneyRivlin):
            K_vol = K_vol + g.K_vol
            if g.viscoelastic:
                K_dev[g.name] = g.K_dev
                weights[g.name] = mat.deviatoric_weight_function(g.material)
            else:
                K_el = K_el + g.K_dev
        else:
            K_el = K_el + g.K_vol + g.K_dev

    # one pattern for everything (explicit zeros), so K(ω) + iωC − ω²M keeps one structure
    names = list(K_dev)
    P, data = common_pattern([M, C, K_el, K_vol] + [K_dev[k] for k in names])

    def csr(d):
        return sp.csr_matrix((d, P.indices.copy(), P.indptr.copy()), shape=(n, n))

    timings["total"] = time.perf_counter() - t0
    return AssembledFE(
        basis=basis, order=order, n_dof=n,
        M=csr(data[0]), C_rayleigh=csr(data[1]), K_elastic=csr(data[2]), K_vol=csr(data[3]),
        K_dev={k: csr(d) for k, d in zip(names, data[4:])}, weights=weights,
        groups=groups, volumetric=volumetric, timings_s=timings)


def assemble_single(mesh: MeshTet, material: Material, order: int = 1, **kw) -> AssembledFE:
    """``assemble`` for a mesh of one material (group name ``'body'``)."""
    return assemble(mesh, np.zeros(mesh.t.shape[1], dtype=np.int64), ("body",),
                    {"body": material}, order=order, **kw)
