"""The handle covering as a continuum: a nearly incompressible elastic layer bonded to the rigid
handle and loaded on its outer face by a given traction field (issue 20 item 2).

The finger's contact treats the 1.5 mm covering as a Winkler layer, ``t_N = E_eff A h / t``
with E_eff = 3 μ_c (``fe_core.model.CoveringSpringParams``): every point of the surface
compresses under its own pressure only, as a layer with free lateral faces would. A layer
bonded to the aluminium cylinder and nearly incompressible (Table 1: D1 = 1e-9 Pa⁻¹, K = 2/D1
= 2 GPa ≫ μ_c = 0.9 MPa) cannot do that: to thin under a contact patch of width a it must
squeeze material sideways through its thickness t, which makes it stiffer by roughly
(a/t)² (the thin-layer "shape factor"), and the compression under a point depends on the
pressure around it. This module solves that layer as a linear continuum so that the
Winkler law's error can be measured for the contact pressures of a preloaded state
(``bench/bench_covering_layer.py``), not assumed.

Formulation: small-strain elasticity σ = 2 μ ε(u) + p I with the pressure p = λ div u as a
separate continuous P1 field (Taylor–Hood P2–P1, inf-sup stable; λ = K − 2μ/3), so the
nearly incompressible layer does not lock::

    ∫ 2μ ε(u) : ε(v) + ∫ p div v = ∫_top t · v          for all v (u = 0 on the bonded face)
    ∫ q div u − ∫ p q / λ = 0                             for all q

Small strain is the layer's regime here: the measured compressions are a few per cent of t
(the Winkler law's 0.4–0.7 mm are 27–47 %, which is why it needs checking).
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import scipy.sparse as sp

__all__ = ["cylinder_layer_mesh", "box_layer_mesh", "sector_around", "layer_faces",
           "layer_displacement", "bonded_layer_stiffness", "bump_radius_m", "cosine_bump"]


def _tensor_tets(a: np.ndarray, b: np.ndarray, c: np.ndarray):
    from skfem import MeshTet
    return MeshTet.init_tensor(np.asarray(a, float), np.asarray(b, float), np.asarray(c, float))


def box_layer_mesh(length_x_m: float, length_y_m: float, thickness_m: float,
                   n_x: int, n_y: int, n_z: int):
    """Flat layer [0, Lx] × [0, Ly] × [0, t] (bonded face z = 0, loaded face z = t)."""
    return _tensor_tets(np.linspace(0.0, length_x_m, n_x + 1),
                        np.linspace(0.0, length_y_m, n_y + 1),
                        np.linspace(0.0, thickness_m, n_z + 1))


def cylinder_layer_mesh(theta_range_rad: Sequence[float], z_range_m: Sequence[float],
                        inner_radius_m: float, thickness_m: float, h_m: float, n_through: int):
    """A sector of the covering: inner_radius ≤ r ≤ inner_radius + thickness (the bonded face
    is r = inner_radius, the handle's surface), θ and z in the given ranges, in-plane size
    ``h_m`` on the outer face, ``n_through`` elements through the thickness."""
    from skfem import MeshTet
    t0, t1 = (float(v) for v in theta_range_rad)
    z0, z1 = (float(v) for v in z_range_m)
    R_out = inner_radius_m + thickness_m
    n_t = max(1, int(np.ceil((t1 - t0) * R_out / h_m)))
    n_z = max(1, int(np.ceil((z1 - z0) / h_m)))
    m = _tensor_tets(np.linspace(t0, t1, n_t + 1), np.linspace(z0, z1, n_z + 1),
                     np.linspace(0.0, thickness_m, n_through + 1))
    th, z, zeta = m.p
    r = inner_radius_m + zeta
    return MeshTet(np.vstack([r * np.cos(th), r * np.sin(th), z]), m.t)


def _layer_system(mesh, mu_Pa: float, bulk_Pa: float):
    """(saddle-point matrix [[A, Bᵀ], [B, −C]], displacement basis, pressure basis) of the
    Taylor–Hood layer (module docstring)."""
    from skfem import Basis, BilinearForm, ElementTetP1, ElementTetP2, ElementVector, asm
    from skfem.helpers import ddot, div, sym_grad

    if not (mu_Pa > 0 and bulk_Pa > 2.0 * mu_Pa / 3.0):
        raise ValueError(f"need μ > 0 and K > 2μ/3, got μ = {mu_Pa}, K = {bulk_Pa}")
    lam = bulk_Pa - 2.0 * mu_Pa / 3.0
    bu = Basis(mesh, ElementVector(ElementTetP2()), intorder=4)
    bp = Basis(mesh, ElementTetP1(), intorder=4)

    @BilinearForm
    def a(u, v, w):
        return 2.0 * mu_Pa * ddot(sym_grad(u), sym_grad(v))

    @BilinearForm
    def b(u, q, w):
        return q * div(u)

    @BilinearForm
    def c(p, q, w):
        return p * q / lam

    K = sp.bmat([[asm(a, bu), asm(b, bu, bp).T], [asm(b, bu, bp), -asm(c, bp)]], format="csr")
    return K, bu, bp


def _fixed_dofs(mesh, bu, bonded, symmetry=()) -> np.ndarray:
    facets = mesh.facets_satisfying(bonded, boundaries_only=True)
    if facets.size == 0:
        raise ValueError("no facet satisfies `bonded`")
    fixed = [bu.get_dofs(facets).all()]
    for selector, k in symmetry:
        fixed.append(bu.get_dofs(mesh.facets_satisfying(selector)).all(f"u^{k + 1}"))
    return np.unique(np.concatenate([np.asarray(d, dtype=np.int64).ravel() for d in fixed]))


def layer_displacement(mesh, mu_Pa: float, bulk_Pa: float,
                       traction: Callable[[np.ndarray], np.ndarray],
                       bonded: Callable[[np.ndarray], np.ndarray],
                       loaded: Callable[[np.ndarray], np.ndarray],
                       probe_points_m: np.ndarray,
                       symmetry: Sequence[tuple[Callable[[np.ndarray], np.ndarray], int]] = (),
                       ) -> np.ndarray:
    """Displacement (k, 3) (m) at ``probe_points_m`` (k, 3) of the layer ``mesh`` (a skfem
    MeshTet) under ``traction(x)`` (x: (3, …) points on the loaded face → (3, …) Pa) on the
    boundary facets where ``loaded(midpoint)`` holds (on a curved face a facet's midpoint lies
    inside the surface by ~h²/8R: select with a tolerance), with u = 0 where
    ``bonded(midpoint)`` holds and, for each ``(selector, component)`` of ``symmetry``, that
    displacement component zero on the selected facets (a symmetry plane)."""
    from skfem import FacetBasis, LinearForm, condense, solve
    from skfem.helpers import dot

    K, bu, bp = _layer_system(mesh, mu_Pa, bulk_Pa)
    facets = mesh.facets_satisfying(loaded, boundaries_only=True)
    if facets.size == 0:
        raise ValueError("no facet satisfies `loaded`")
    fb = FacetBasis(mesh, bu.elem, facets=facets, intorder=6)

    @LinearForm
    def load(v, w):
        return dot(traction(w.x), v)

    rhs = np.concatenate([load.assemble(fb), np.zeros(bp.N)])
    D = _fixed_dofs(mesh, bu, bonded, symmetry)
    x = solve(*condense(K, rhs, D=D), solver=_solver())
    # skfem stacks a vector basis' probes component-major: [u1 at all points, u2 …, u3 …]
    P = bu.probes(np.asarray(probe_points_m, dtype=float).T)
    return np.asarray(P @ x[:bu.N]).reshape(3, -1).T


def cosine_bump(distance_m: np.ndarray, radius_m) -> np.ndarray:
    """(1 + cos(π d/ρ))/2 inside d < ρ, 0 outside: the shape a contact node's force is spread
    by over the covering (unnormalised; ∫ over the plane = π ρ² (1/2 − 2/π²))."""
    d = np.asarray(distance_m, dtype=float)
    return np.where(d < radius_m, 0.5 * (1.0 + np.cos(np.pi * np.minimum(d, radius_m)
                                                      / radius_m)), 0.0)


def layer_faces(handle_radius_m: float, thickness_m: float, n_through: int):
    """(bonded, outer) facet selectors of a ``cylinder_layer_mesh``: a facet's midpoint lies
    ~h²/8R inside a curved face, and the nearest interior facet's a third of an element layer
    from it, so each face is taken within 0.15 t / n_through."""
    tol = 0.15 * thickness_m / n_through
    outer = handle_radius_m + thickness_m - tol
    return (lambda X: np.hypot(X[0], X[1]) < handle_radius_m + tol,
            lambda X: np.hypot(X[0], X[1]) > outer)


def sector_around(theta_rad: np.ndarray, z_m: np.ndarray, handle_radius_m: float,
                  thickness_m: float, margin_m: float, h_m: float, n_through: int):
    """``cylinder_layer_mesh`` over the points' θ and z ranges, ``margin_m`` beyond them on the
    outer face."""
    R = handle_radius_m + thickness_m
    return cylinder_layer_mesh((theta_rad.min() - margin_m / R, theta_rad.max() + margin_m / R),
                               (z_m.min() - margin_m, z_m.max() + margin_m),
                               handle_radius_m, thickness_m, h_m, n_through)


def bump_radius_m(area_m2: np.ndarray) -> np.ndarray:
    """Radius ρ of the cosine bump (1 + cos(π r/ρ))/2 that spreads a contact node's force over
    the covering: twice the radius of the node's equal-area disc, so that neighbouring bumps
    overlap and the spread load is smooth at the node spacing."""
    return 2.0 * np.sqrt(np.asarray(area_m2, dtype=float) / np.pi)


def bonded_layer_stiffness(points_m: np.ndarray, areas_m2: np.ndarray, handle_radius_m: float,
                           thickness_m: float, mu_Pa: float, bulk_Pa: float,
                           h_m: float = 1.0e-3, n_through: int = 3,
                           margin_thicknesses: float = 6.0, chunk: int = 96) -> np.ndarray:
    """Stiffness (3k, 3k) (N/m, global x, y, z per node) of the covering as seen by k skin
    nodes sticking to it: the force on the nodes for their displacement relative to the
    handle, f = K_L (u − u_h).

    The covering is the bonded Taylor–Hood layer of the module docstring on a sector of the
    cylinder around the nodes (``margin_thicknesses`` thicknesses beyond them, at least a bump
    radius, u = 0 on the handle's face). Node j's force is spread over the outer face by a cosine bump of radius
    ``bump_radius_m(A_j)`` normalised to unit resultant (ℓ_j = ∫ φ_j N dA), and the node's
    displacement is the same bump's weighted mean of the surface displacement, so the
    compliance G = ℓᵀ K⁻¹ ℓ is symmetric positive definite (a Galerkin pair) and K_L = G⁻¹.
    One factorisation, 3k back-substitutions in chunks of ``chunk``."""
    from skfem import ElementTetP2, FacetBasis

    pts = np.asarray(points_m, dtype=float)
    A = np.asarray(areas_m2, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or A.shape != (len(pts),) or not (A > 0).all():
        raise ValueError(f"need points (k, 3) and positive areas (k,), got {pts.shape}, {A.shape}")
    R = handle_radius_m + thickness_m
    th = np.arctan2(pts[:, 1], pts[:, 0])
    if np.ptp(th) > np.pi:
        raise ValueError("the nodes span more than half the handle: unsupported sector")
    rho = bump_radius_m(A)
    margin = max(margin_thicknesses * thickness_m, rho.max() + thickness_m)   # bumps inside
    mesh = sector_around(th, pts[:, 2], handle_radius_m, thickness_m, margin, h_m, n_through)
    K, bu, bp = _layer_system(mesh, mu_Pa, bulk_Pa)
    bonded, outer = layer_faces(handle_radius_m, thickness_m, n_through)
    top = mesh.facets_satisfying(outer, boundaries_only=True)
    fs = FacetBasis(mesh, ElementTetP2(), facets=top, intorder=6)
    # scalar P2 DOF → the vector basis' DOF of component c (nodal first, then edges)
    vec = np.concatenate([np.asarray(bu.nodal_dofs), np.asarray(bu.edge_dofs)], axis=1)
    if vec.shape[1] != fs.N:
        raise RuntimeError("unexpected P2 DOF layout (vertices, then one per edge)")
    # bump values at the face's quadrature points
    X = np.asarray(fs.global_coordinates()).reshape(3, -1)    # (3, nf·nq)
    q = np.column_stack([np.arctan2(X[1], X[0]) * R, X[2]])
    c = np.column_stack([th * R, pts[:, 2]])
    dx = np.asarray(fs.dx).ravel()
    rows, cols, vals = [], [], []
    for j in range(len(pts)):
        d = np.hypot(q[:, 0] - c[j, 0], q[:, 1] - c[j, 1])
        near = np.flatnonzero(d < rho[j])
        rows.append(near)
        cols.append(np.full(near.size, j))
        vals.append(cosine_bump(d[near], rho[j]))
    Phi = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                        shape=(len(q), len(pts)))
    Phi = Phi.multiply(dx[:, None]).tocsr()
    Phi = Phi.multiply(1.0 / np.asarray(Phi.sum(axis=0)).ravel()[None, :]).tocsr()  # ∫φ = 1
    nf, nq = fs.dx.shape
    fq = np.arange(nf * nq)
    L_scalar = sp.csr_matrix((fs.N, len(pts)))
    for i in range(len(fs.basis)):
        Ni = np.asarray(fs.basis[i][0]).ravel()
        dofs = np.repeat(np.asarray(fs.element_dofs[i]), nq)
        S = sp.csr_matrix((Ni, (fq, dofs)), shape=(nf * nq, fs.N))
        L_scalar = L_scalar + S.T @ Phi
    L_scalar = L_scalar.tocoo()
    n_all = K.shape[0]
    Lr, Lc, Lv = [], [], []
    for comp in range(3):
        Lr.append(vec[comp, L_scalar.row])
        Lc.append(3 * L_scalar.col + comp)
        Lv.append(L_scalar.data)
    L = sp.csr_matrix((np.concatenate(Lv), (np.concatenate(Lr), np.concatenate(Lc))),
                      shape=(n_all, 3 * len(pts)))
    D = _fixed_dofs(mesh, bu, bonded)
    free = np.setdiff1d(np.arange(n_all), D)
    Kff = K[free][:, free].tocsr()
    Lf = L[free].toarray()
    solve = _solver()
    G = np.empty((Lf.shape[1], Lf.shape[1]))
    for lo in range(0, Lf.shape[1], chunk):
        Xc = solve(Kff, Lf[:, lo:lo + chunk]) if solve else sp.linalg.spsolve(
            Kff.tocsc(), Lf[:, lo:lo + chunk])
        G[:, lo:lo + chunk] = Lf.T @ np.asarray(Xc).reshape(len(free), -1)
    G = 0.5 * (G + G.T)
    return np.linalg.inv(G)


def _solver():
    """PARDISO when installed (the saddle-point system is symmetric indefinite), else SuperLU."""
    try:
        import pypardiso
    except ImportError:
        return None
    return lambda A, b: pypardiso.spsolve(sp.csr_matrix(A), b)
