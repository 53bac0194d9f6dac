"""Prototype (issue 20, item 1): small-strain mixed u–p forms for the nearly incompressible
soft tissue, to choose by measurement the pair that replaces P2–P0 mean dilatation.

Why a separate module: ``fe_core.hyperelastic`` hard-codes P2 displacements and an
element-local pressure (P0 or P1disc) condensed element by element. Before any of that is
changed, the candidates are compared here in the linear, undeformed setting of the
independent check (coarse distal segment, 1 kHz, |u| at the dorsal point,
shared/notes/measured-facts.md), where each is a few scikit-fem forms.

Pairs (displacement space / pressure space), ``PAIRS``, and what was measured
(``bench/bench_mixed_forms.py``, ``tests/fe_core/test_mixed_forms.py``):

``"P2-P0"``       P2 / element constant. Today's mean dilatation (``fe_core.assembly``
                  ``volumetric='mean'``). No kernel modes, but the discrete inf–sup constant
                  falls like h on 3-D meshes (unit cube clamped on one face: β_h = 0.67,
                  0.31, 0.23, 0.18, 0.15, 0.13 for n = 1…6; unstructured gmsh cubes alike),
                  so it is not uniformly stable in 3-D, contrary to ``fe_core.hyperelastic``'s
                  docstring; its element pressure jumps by O(1) between neighbours on the
                  finger. The dilatation inside an element is free (issue 20).
``"P2-P1disc"``   P2 / linear, discontinuous. On affine tetrahedra div u of a P2 field is
                  linear and discontinuous, so the projection is the identity: this *is* the
                  displacement formulation (full integration of the soft tissue), kernel
                  modes and all; it locks (1.51 vs P2–P0's 0.34 on the coarse segment).
``"P2+-P1disc"``  P2 enriched with the four cubic face bubbles and the quartic cell bubble
                  (scikit-fem ``ElementTetCCR``, 15 nodes) / linear discontinuous: the 3-D
                  Crouzeix–Raviart element. β_h ≈ 0.34 (structured), ≈ 0.24 (unstructured) as
                  h → 0; pressure element-local (condensable); 3× the displacement DOFs.
``"P2-P1"``       Taylor–Hood: P2 / continuous P1 over the soft-tissue elements. β_h ≈ 0.56;
                  the pressure is a global field (saddle-point system, +4 % unknowns).
``"P2-full"``     P2, volumetric term integrated exactly (no pressure space; the locking
                  reference; equal to P2-P1disc in the soft tissue).

Volumetric energy with a pressure space Q_h (p = K Π_Q div u, Π_Q the L² projection)::

    a_vol(u, v) = K (Π_Q div u, Π_Q div v) = K Bᵀ M_p⁻¹ B,   B = (q, div u),  M_p = (p, q)

For a discontinuous Q_h, M_p is block-diagonal per element and the product is formed
element by element (static condensation, what ``fe_core.hyperelastic`` does today). For
Taylor–Hood M_p⁻¹ is dense: the pressure stays an unknown,

    [ Z_uu   Bᵀ            ] [u]   [f]
    [ B     −M_p / K*(ω)   ] [p] = [0],   K*(ω) = K (1 + iωβ)

(β of the group's Rayleigh damping, applied to the volumetric stiffness as eq. 6 and
``fe_core.assembly`` do; p here is the pressure in Pa, positive in tension).
Hard groups (bone, nail, HCT) are assembled exactly as ``fe_core.assembly`` does them
(one-point volumetric rule), on the displacement space of the pair.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np
import scipy.sparse as sp
from skfem import (Basis, BilinearForm, ElementTetCCR, ElementTetDG, ElementTetP0,
                   ElementTetP1, ElementTetP2, ElementVector, asm)
from skfem.helpers import ddot, div, dot, grad, sym_grad

from . import materials as mat

__all__ = ["PAIRS", "MixedPair", "divergence_pressure", "pressure_mass", "vector_mass",
           "deviatoric", "volumetric", "vector_laplace", "pressure_blocks",
           "condense_discontinuous", "SegmentOperators", "segment_operators",
           "inf_sup_constant", "pressure_jump_ratio"]


# ----------------------------------------------------------------------------------------------
# Forms (unit coefficients; material constants are applied as scalars per group)
# ----------------------------------------------------------------------------------------------

@BilinearForm
def divergence_pressure(u, q, w):
    """B: ∫ q div u dV (trial u vector, test q scalar pressure); shape (N_p, N_u)."""
    return div(u) * q


@BilinearForm
def pressure_mass(p, q, w):
    """M_p: ∫ p q dV."""
    return p * q


@BilinearForm
def vector_mass(u, v, w):
    """∫ u·v dV (× ρ)."""
    return dot(u, v)


@BilinearForm
def deviatoric(u, v, w):
    """∫ 2 dev ε(u) : dev ε(v) dV (× μ)."""
    return 2.0 * (ddot(sym_grad(u), sym_grad(v)) - div(u) * div(v) / 3.0)


@BilinearForm
def volumetric(u, v, w):
    """∫ div u div v dV (× K)."""
    return div(u) * div(v)


@BilinearForm
def vector_laplace(u, v, w):
    """∫ ∇u : ∇v dV: the H¹₀ norm of the inf–sup quotient."""
    return ddot(grad(u), grad(v))


# ----------------------------------------------------------------------------------------------
# Pairs
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MixedPair:
    """A displacement element and a pressure treatment of the Mooney–Rivlin groups.

    ``pressure``: a scalar element for the pressure, or None (``volumetric_rule`` then says how
    ∫ K div u div v is integrated: 'full' exactly, 'mean' one point). ``continuous``: the
    pressure is shared between elements (cannot be condensed per element).
    ``degree``: polynomial degree of the displacement (sets the quadrature orders).
    """
    name: str
    displacement: Callable[[], object]
    pressure: Callable[[], object] | None
    continuous: bool
    degree: int
    volumetric_rule: str = "projected"

    def u_element(self):
        return ElementVector(self.displacement())

    def intorder(self, form: str) -> int:
        d = self.degree
        return {"mass": min(2 * d, 8), "stiffness": 2 * (d - 1),
                "mixed": (d - 1) + 1}[form]


PAIRS: dict[str, MixedPair] = {
    "P2-P0": MixedPair("P2-P0", ElementTetP2, ElementTetP0, False, 2),
    "P2-P1disc": MixedPair("P2-P1disc", ElementTetP2, lambda: ElementTetDG(ElementTetP1()),
                           False, 2),
    "P2+-P1disc": MixedPair("P2+-P1disc", ElementTetCCR, lambda: ElementTetDG(ElementTetP1()),
                            False, 4),
    "P2-P1": MixedPair("P2-P1", ElementTetP2, ElementTetP1, True, 2),
    "P2-full": MixedPair("P2-full", ElementTetP2, None, False, 2, volumetric_rule="full"),
}


def _sub_basis(mesh, elem, idx, intorder, dofs):
    return Basis(mesh, elem, elements=idx, intorder=intorder, dofs=dofs, disable_doflocs=True)


def pressure_blocks(mesh, ubasis, elements: np.ndarray, pair: MixedPair):
    """(B, M_p, blocks) of ``pair`` on the elements ``elements``: B (n_p, N_u) = ∫ q div u,
    M_p (n_p, n_p) = ∫ p q, with the pressure DOFs compressed to those the elements use
    (P1: their vertices; P0/P1disc: theirs). ``blocks`` (E, n_loc_p) local pressure indices
    per element (for condensation). Quadrature: exact for q div u and p q."""
    pe = pair.pressure()
    q = max(pair.intorder("mixed"), 2)
    pb = Basis(mesh, pe, elements=elements, intorder=q)
    ub = _sub_basis(mesh, pair.u_element(), elements, q, ubasis.dofs)
    B = asm(divergence_pressure, ub, pb).tocsr()
    Mp = asm(pressure_mass, pb).tocsr()
    used = np.unique(pb.element_dofs)
    blocks = np.searchsorted(used, pb.element_dofs.T)
    return B[used], Mp[used][:, used], blocks


def _local_blocks(Mp: sp.spmatrix, blocks: np.ndarray) -> np.ndarray:
    """(E, k, k) diagonal blocks of a block-diagonal M_p (``blocks`` (E, k) their indices)."""
    E, k = blocks.shape
    elem = np.empty(Mp.shape[0], dtype=int)
    loc = np.empty(Mp.shape[0], dtype=int)
    elem[blocks.ravel()] = np.repeat(np.arange(E), k)
    loc[blocks.ravel()] = np.tile(np.arange(k), E)
    C = Mp.tocoo()
    if np.any(elem[C.row] != elem[C.col]):
        raise ValueError("M_p couples two elements: not a discontinuous pressure")
    out = np.zeros((E, k, k), dtype=Mp.dtype)
    np.add.at(out, (elem[C.row], loc[C.row], loc[C.col]), C.data)
    return out


def condense_discontinuous(B: sp.csr_matrix, Mp: sp.csr_matrix, blocks: np.ndarray
                           ) -> sp.csr_matrix:
    """Bᵀ M_p⁻¹ B for a block-diagonal M_p (one block per element, ``blocks`` its indices):
    the volumetric stiffness per unit bulk modulus with the pressure condensed element by
    element. Requires that no pressure DOF is shared between elements."""
    E, k = blocks.shape
    if len(np.unique(blocks)) != blocks.size:
        raise ValueError("pressure DOFs shared between elements: use the saddle-point form")
    inv = np.linalg.inv(_local_blocks(Mp, blocks))
    rows = np.broadcast_to(blocks[:, :, None], (E, k, k)).ravel()
    cols = np.broadcast_to(blocks[:, None, :], (E, k, k)).ravel()
    Minv = sp.csr_matrix((inv.ravel(), (rows, cols)), shape=Mp.shape)
    return (B.T @ Minv @ B).tocsr()


# ----------------------------------------------------------------------------------------------
# Operators of a multi-material mesh
# ----------------------------------------------------------------------------------------------

@dataclass
class SegmentOperators:
    """Linear operators of a mesh under one pair (real, SI).

    Z(ω) = K_el + Σ_g w_g(ω) K_dev[g] + iω C − ω² M  (+ the volumetric part of each
    Mooney–Rivlin group: condensed into ``K_vol`` (with C holding β K_vol) for discontinuous
    pressures, or the saddle blocks ``saddle[g] = (B, M_p, K, β)`` for continuous ones).
    """
    pair: MixedPair
    basis: object
    n_u: int
    M: sp.csr_matrix
    C: sp.csr_matrix
    K_el: sp.csr_matrix
    K_vol: sp.csr_matrix
    K_dev: dict = field(default_factory=dict)
    weights: dict = field(default_factory=dict)
    saddle: dict = field(default_factory=dict)

    @property
    def n_p(self) -> int:
        return sum(b[0].shape[0] for b in self.saddle.values())

    @property
    def n(self) -> int:
        return self.n_u + self.n_p

    def matrix(self, omega: float) -> sp.csr_matrix:
        """The (saddle-point, if any) dynamic stiffness at ω (rad/s), displacement DOFs first."""
        Z = (self.K_el + self.K_vol).astype(complex) + 1j * omega * self.C - omega ** 2 * self.M
        for g, Kd in self.K_dev.items():
            Z = Z + complex(np.asarray(self.weights[g](np.asarray(omega)))) * Kd
        if not self.saddle:
            return Z.tocsr()
        Bs = sp.vstack([s[0] for s in self.saddle.values()]).tocsr()
        D = sp.block_diag([-s[1] / (s[2] * (1.0 + 1j * omega * s[3]))
                           for s in self.saddle.values()])
        return sp.bmat([[Z, Bs.T], [Bs, D]], format="csr")


def segment_operators(mesh, element_group: np.ndarray, group_names, materials: Mapping,
                      pair: MixedPair | str, rayleigh_volumetric: bool = True
                      ) -> SegmentOperators:
    """Assemble M, Rayleigh C, the split stiffness and the volumetric treatment of ``pair``.

    Linear elastic groups: ``fe_core.assembly``'s treatment (deviatoric exact, volumetric
    one-point), on the pair's displacement space. Mooney–Rivlin groups: bulk K = 2/D1 and
    μ = 2 (C10 + C01) (``materials.bulk_shear``), volumetric term by the pair.
    """
    if isinstance(pair, str):
        pair = PAIRS[pair]
    el = pair.u_element()
    basis = Basis(mesh, el, intorder=pair.intorder("mass"))
    n = basis.N
    zero = sp.csr_matrix((n, n))
    M, C, K_el, K_vol = zero, zero, zero, zero
    K_dev, weights, saddle = {}, {}, {}
    eg = np.asarray(element_group)
    for gi, name in enumerate(group_names):
        idx = np.flatnonzero(eg == gi)
        if idx.size == 0:
            continue
        m = materials[name]
        bulk, shear = mat.bulk_shear(m)
        Mg = mat.density(m) * asm(vector_mass, _sub_basis(mesh, el, idx, pair.intorder("mass"),
                                                          basis.dofs))
        Kdev = shear * asm(deviatoric, _sub_basis(mesh, el, idx, pair.intorder("stiffness"),
                                                  basis.dofs))
        Kv = None
        if isinstance(m, mat.MooneyRivlin) and pair.pressure is not None:
            B, Mp, blocks = pressure_blocks(mesh, basis, idx, pair)
            if pair.continuous:
                saddle[name] = (B, Mp, bulk, m.rayleigh.beta_s if rayleigh_volumetric else 0.0)
            else:
                Kv = bulk * condense_discontinuous(B, Mp, blocks)
        else:
            rule = 0 if (pair.volumetric_rule != "full" and not isinstance(m, mat.MooneyRivlin)
                         ) or pair.volumetric_rule == "mean" else pair.intorder("stiffness")
            Kv = bulk * asm(volumetric, _sub_basis(mesh, el, idx, rule, basis.dofs))
        r = m.rayleigh
        Cg = r.alpha_per_s * Mg + r.beta_s * (Kdev + (Kv if (Kv is not None and
                                                              rayleigh_volumetric) else 0))
        M, C = M + Mg, C + Cg
        if Kv is not None:
            if isinstance(m, mat.MooneyRivlin):
                K_vol = K_vol + Kv
            else:
                K_el = K_el + Kv
        if isinstance(m, mat.MooneyRivlin) and mat.is_viscoelastic(m):
            K_dev[name] = Kdev.tocsr()
            weights[name] = mat.deviatoric_weight_function(m)
        else:
            K_el = K_el + Kdev
    return SegmentOperators(pair, basis, n, M.tocsr(), sp.csr_matrix(C), K_el.tocsr(),
                            K_vol.tocsr(), K_dev, weights, saddle)


# ----------------------------------------------------------------------------------------------
# Stability indicators
# ----------------------------------------------------------------------------------------------

def inf_sup_constant(mesh, pair: MixedPair | str, clamped: np.ndarray, n_modes: int = 3,
                     drop_constant: bool = False):
    """Smallest discrete inf–sup values β_h of ``pair`` on ``mesh`` with the displacement
    DOFs ``clamped`` fixed: the square roots of the smallest eigenvalues λ of
    B A⁻¹ Bᵀ q = λ M_p q (A the vector Laplacian on the free DOFs), ascending.

    Clamp part of the boundary (one face): then no pressure is in the kernel of Bᵀ unless the
    pair has a spurious mode. With the whole boundary clamped the constant pressure is in
    the kernel (``drop_constant=True`` drops it), and so is the pressure of every element
    whose DOFs are all on the boundary (corner tetrahedra of a structured mesh), which hides
    the pair's real behaviour. Dense: small meshes only."""
    import scipy.linalg as sla
    import scipy.sparse.linalg as spla
    if isinstance(pair, str):
        pair = PAIRS[pair]
    basis = Basis(mesh, pair.u_element(), intorder=pair.intorder("stiffness"))
    A = asm(vector_laplace, basis).tocsr()
    free = np.setdiff1d(np.arange(basis.N), clamped)
    B, Mp, _ = pressure_blocks(mesh, basis, np.arange(mesh.t.shape[1]), pair)
    Bf = B[:, free].toarray()
    lu = spla.splu(A[free][:, free].tocsc())
    S = Bf @ lu.solve(Bf.T)
    S = 0.5 * (S + S.T)
    k = int(drop_constant)
    lam = sla.eigh(S, Mp.toarray(), eigvals_only=True, subset_by_index=[0, n_modes - 1 + k])
    return np.sqrt(np.clip(lam, 0.0, None))[k:]


def pressure_jump_ratio(mesh, pair: MixedPair | str, elements: np.ndarray,
                        u: np.ndarray | None = None, p: np.ndarray | None = None) -> float:
    """Oscillation of the pressure on ``elements``: RMS over the faces shared by two of them
    of the jump of the element-mean pressure, divided by the RMS element-mean pressure. A
    checkerboard gives O(1) on every mesh, a smooth field O(h).

    Discontinuous pairs: from the displacement u (the pressure is K* Π_Q div u; the factor
    cancels in the ratio). Continuous pair: pass its pressure unknowns ``p`` (recovering them
    from u amplifies the solve's round-off by K/μ)."""
    if isinstance(pair, str):
        pair = PAIRS[pair]
    q = max(pair.intorder("mixed"), 2)
    pb = Basis(mesh, pair.pressure(), elements=elements, intorder=q)
    used = np.unique(pb.element_dofs)
    if p is None:
        if pair.continuous:
            raise ValueError("the continuous pair's pressure is an unknown: pass p")
        basis = Basis(mesh, pair.u_element(), intorder=pair.intorder("mass"))
        B, Mp, blocks = pressure_blocks(mesh, basis, elements, pair)
        Bu = B @ u
        p = np.zeros(B.shape[0], dtype=complex)
        p[blocks] = np.linalg.solve(_local_blocks(Mp, blocks), Bu[blocks][..., None])[..., 0]
    full = np.zeros(pb.N, dtype=complex)
    full[used] = p
    vals = pb.interpolate(full).value                          # (E, Q)
    dx = np.asarray(pb.dx)
    mean = (vals * dx).sum(axis=1) / dx.sum(axis=1)
    inset = -np.ones(mesh.t.shape[1], dtype=int)
    inset[elements] = np.arange(len(elements))
    a, b = mesh.f2t
    ok = (b >= 0) & (inset[a] >= 0) & (inset[np.where(b >= 0, b, 0)] >= 0)
    jumps = mean[inset[a[ok]]] - mean[inset[b[ok]]]
    return float(np.sqrt(np.mean(np.abs(jumps) ** 2)) / np.sqrt(np.mean(np.abs(mean) ** 2)))


def dilatation_ratio(mesh, pair: MixedPair | str, u: np.ndarray, elements: np.ndarray,
                     intorder: int = 4) -> tuple[float, float]:
    """How much dilatation a displacement field keeps in the nearly incompressible elements:
    (RMS, max) of |div u| over the degree-``intorder`` quadrature points of ``elements``,
    each divided by the RMS of |dev ε(u)| there.

    Why: the linear counterpart of issue 20's inverted interiors. The volumetric energy only
    sees Π_Q div u; whatever part of div u lies outside the pressure space is free, and under
    a large pressure the initial-stress term drives exactly that part (det F far from 1 inside
    elements whose mean J is 1). A pair that constrains the dilatation pointwise keeps this
    ratio at O(μ/K) plus discretisation error; P2–P0 leaves the within-element linear part
    free."""
    if isinstance(pair, str):
        pair = PAIRS[pair]
    full = Basis(mesh, pair.u_element(), intorder=2)
    b = _sub_basis(mesh, pair.u_element(), elements, intorder, full.dofs)
    G = b.interpolate(u).grad                                  # (3, 3, E, Q)
    dv = G[0, 0] + G[1, 1] + G[2, 2]
    eps = 0.5 * (G + np.swapaxes(G, 0, 1))
    dev = eps - dv / 3.0 * np.eye(3)[:, :, None, None]
    dx = np.asarray(b.dx)
    dev2 = (np.abs(dev) ** 2).sum(axis=(0, 1))
    rms_dev = np.sqrt((dev2 * dx).sum() / dx.sum())
    rms_div = np.sqrt((np.abs(dv) ** 2 * dx).sum() / dx.sum())
    return float(rms_div / rms_dev), float(np.abs(dv).max() / rms_dev)
