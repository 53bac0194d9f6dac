"""Linearise the hybrid finger about a static grip (``fe_core.preload.PreloadState``).

Returns the same ``SecondOrderModel`` as ``fe_core.model.build_linear_model`` (same DOF
layout, inputs handle_x/y/z, outputs distal/middle/proximal/palm x, y, z, meta) so the harmonic
solve and the ROM work unchanged::

    [K0 + Σ_g w_g(ω) K_iso,g + iω C − ω² M] q = (B_K + iω B_C) u_h

Stiffness (total Lagrangian, tangent at the deformed base state u*):
- every group's consistent tangent ∂f_int/∂u at u* (material + geometric, i.e. initial-stress
  terms), soft tissue with the preload's element pressures (``PreloadState.pressure_order``:
  constant by default, linear discontinuous as an option) condensed per element
  (``fe_core.hyperelastic.condensed_response``; for P0 that is the mean-dilatation tangent) and
  split into K_vol,g (volumetric: the condensed constraint and the pressure's geometric term)
  and K_iso,g (isochoric: ∂P_iso/∂F, material and geometric). The Prony series acts on shear only (eq. 3), so K_iso,g is weighted by
  w_g(ω) = g̃(ω)/g̃(0) (``fe_core.materials.deviatoric_weight_function`` of the long-term law the
  preload used: the static state is relaxed, the vibration sees the dynamic modulus).
  Weighting the whole isochoric tangent (its initial-stress part too) is the choice made here:
  the isochoric stress itself is a viscoelastic (relaxed) quantity.
- contact: each candidate node in contact at u* (t_N > 0) becomes a sticking spring on the
  relative motion u_i − u_h (the handle translates rigidly, so the analytic cylinder, its
  normal and the anchor move with it)::

      K_i = k_n n nᵀ + k_t (I − n nᵀ) − (t_N / r)(P⊥ − n nᵀ)                     (N/m)

  k_n = E_eff A_i / t (the preload's normal penalty, the covering's Winkler stiffness), k_t =
  μ_c A_i / t (its shear stiffness = the preload's sticking penalty), n the cylinder normal at
  the deformed node, the last term the follower normal force's curvature stiffness (symmetric;
  ~1 % of k_t at 100 kPa). Slipping nodes of the preload are taken as sticking: the vibration
  amplitude (10 mm/s ↔ µm above 100 Hz) is far below the preload's slip distances.
  ``contact_nodes='tied'`` instead ties the mesh's 'contact' set exactly as
  ``fe_core.model`` does (the zero-preload check). Under the preloaded contact forces the
  covering, bonded to the handle and nearly incompressible, compresses ~4× less than this
  Winkler law says (``bench/bench_covering_layer.py``); ``covering='bonded_layer'`` puts the
  layer itself in instead (``linearise``'s docstring: what it changes and why it is not yet
  the pipeline's choice).
- palm mass, its ground and handle links and the joint spring-dashpots: ``fe_core.model``.

Damping: the covering's Rayleigh constants on the contact springs' relative motion,
c_i = β_c (k_n n nᵀ + k_t (I − n nᵀ)) + α_c ρ_c A_i t I (as ``fe_core.joints``); material
Rayleigh per group C = Σ_g (α_g M_g + β_g K_g) with K_g the group's *reference* (undeformed,
long-term) stiffness from ``fe_core.assembly``. Why the reference and not the base-state
tangent: (a) it is positive semi-definite by construction, whereas a group's tangent at the
preloaded state contains the initial-stress term U'(θ) H (p ≈ 10⁵ Pa ≫ μ ≈ 3·10³ Pa), which is
indefinite on its own — β times it could give negative damping; (b) the paper's discussion
treats the damping factor as a material constant, the stiffness (hence critical damping)
growing with the grip. Mass on the reference configuration (total Lagrangian: unchanged).

Implementation: the preloaded pieces are packed into an ``AssembledFE`` and handed to
``fe_core.model.reduce_model`` (with an empty contact set); this module then adds its own
contact springs, which ``reduce_model``'s API does not take (a thin adapter, no edit there).
"""
from __future__ import annotations

import dataclasses
import time
from types import SimpleNamespace
from typing import Literal, Mapping

import numpy as np
import scipy.sparse as sp

from lumped.params import PalmArmParams

from . import joints as jt
from .assembly import assemble
from .hyperelastic import condensed_response, element_group, group_response
from .linear_model import SecondOrderModel
from .materials import LinearElastic, MooneyRivlin, deviatoric_weight_function, is_viscoelastic
from .model import (CoveringSpringParams, JointParams, contact_force_operator, reduce_model,
                    skfem_mesh)
from .preload import PreloadState, long_term_material, static_law
from .solvers import common_pattern

__all__ = ["linearise", "preloaded_fe", "preloaded_contact_springs"]


def preloaded_fe(mesh, materials: Mapping, displacement_m: np.ndarray,
                 rayleigh_volumetric: bool = True, pressure_order: int = 0,
                 element: str = "p2"):
    """``AssembledFE`` whose stiffness parts are the tangents at ``displacement_m``.

    M and C_rayleigh (and ``groups``) are the reference ones of ``fe_core.assembly.assemble``
    (P2, 'mean' volumetric); K_elastic = Σ linear-group tangents (+ isochoric tangents of
    non-viscoelastic Mooney–Rivlin groups), K_vol = Σ volumetric tangents, K_dev[g] = the
    isochoric tangent of each viscoelastic group with its weight w_g. Linear elastic groups:
    their reference stiffness of ``assemble`` plus the change of their SVK tangent from 0 to u*
    (so the volumetric one-point rule of 'mean' is kept, as in ``fe_core.model``; the preload
    integrates them fully — bone is ~10⁶× stiffer than the tissue, so this only touches the
    HCT's locking, not the grip). DOF numbering: the
    vector P2 (or CCR, ``element``) basis of ``assemble``, which is 3·node + component of the
    scalar basis used by ``fe_core.hyperelastic`` (checked). ``element='ccr'`` with
    ``pressure_order=1`` is the Crouzeix–Raviart soft tissue (``fe_core.solid_element``): the
    tangents are integrated with the static stage's degree-6 rule.
    """
    from .solid_element import scalar_basis, static_intorder
    used = {g: materials[g] for g in mesh.group_names if g in materials}
    sm = skfem_mesh(mesh)
    # the linear model of the same discretisation: M, Rayleigh C and (at u = 0) K equal
    # fe_core.model's with this volumetric term
    vol = "p1disc" if pressure_order == 1 else "mean"
    fe = assemble(sm, mesh.element_group, mesh.group_names, used,
                  order="ccr" if element == "ccr" else 2, volumetric=vol,
                  rayleigh_volumetric=rayleigh_volumetric)
    sbasis = scalar_basis(sm, element, static_intorder(element))
    for kind in ("nodal_dofs", "edge_dofs", "facet_dofs", "interior_dofs"):
        v, sc = getattr(fe.basis, kind), getattr(sbasis, kind)
        if v.size and not np.array_equal(v, 3 * sc[0][None, :] + np.arange(3)[:, None]):
            raise RuntimeError(f"vector and scalar {element} DOF numberings differ ({kind})")
    u = np.asarray(displacement_m, dtype=float)
    if u.shape != (fe.n_dof,):
        raise ValueError(f"displacement has {u.shape} entries, expected ({fe.n_dof},)")
    n = fe.n_dof
    zero = sp.csr_matrix((n, n))
    K_el, K_vol, K_dev, weights = zero, zero, {}, {}
    eg = np.asarray(mesh.element_group)
    for gi, name in enumerate(mesh.group_names):
        idx = np.flatnonzero(eg == gi)
        if idx.size == 0 or name not in used:
            continue
        m = used[name]
        if isinstance(m, MooneyRivlin):
            lt = long_term_material(m)
            # the pressure space the preload was solved in, eliminated per element (for P0
            # this is the mean-dilatation tangent, tested equal)
            grp = element_group(sbasis, lt, idx, formulation="mixed_up", name=name,
                                pressure_order=pressure_order)
            r = condensed_response(grp, u, split=True)
            K_vol = K_vol + r.tangent_vol
            if is_viscoelastic(m):
                K_dev[name] = r.tangent_iso.tocsr()
                weights[name] = deviatoric_weight_function(lt)
            else:
                K_el = K_el + r.tangent_iso
        elif isinstance(m, LinearElastic):
            # at a deformed state: the consistent tangent of the static stage's law (SVK, or
            # neo-Hookean for HCT), integrated fully as the preload does. Why not "reference
            # stiffness + (tangent(u*) − tangent(0))": the reference one integrates the
            # volumetric part with one point (fe_core.assembly's 'mean'), and that difference
            # is not rotated with the phalanx — measured at a 2 N grip (bone rotated ~0.5 rad):
            # 81 negative eigenvalues of the static stiffness, 0 with the full tangent.
            # At u = 0 the linear model's operator is kept, so the zero-preload linearisation
            # equals fe_core.model exactly (they differ only by the bone/HCT volumetric rule).
            law = static_law(name, m)
            grp = element_group(sbasis, law, idx, formulation="displacement", name=name)
            if np.any(u[grp.dofs] != 0.0):
                K_el = K_el + group_response(grp, u, need_tangent=True).tangent
            else:
                K_el = K_el + fe.groups[name].K
        else:
            raise TypeError(f"group {name!r}: unsupported material {type(m).__name__}")
    return dataclasses.replace(fe, K_elastic=sp.csr_matrix(K_el), K_vol=sp.csr_matrix(K_vol),
                               K_dev=K_dev, weights=weights)


def finite_rotation_terms(state: PreloadState, mesh, materials: Mapping,
                          palm_arm: PalmArmParams, joints: JointParams,
                          contact: CoveringSpringParams):
    """(∂N/∂q (n_fe, n), geometric stiffness (n, n)) of the end faces' finite rotations at the
    base state, in the linear model's unknowns (n = free FE DOFs + joint coordinates, the first
    n of the preload's), or (None, None) for the undeformed state.

    Why: the preload rotates the phalanges by up to tenths of a radian; linearising with the
    small-rotation map T would move each rotated face non-rigidly (δθ × d with the reference
    arm d instead of the rotated one), loading the 17.5 GPa bone with spurious strain. The
    geometric term Σ_f A_fᵀ H_f A_f is the face reactions' (internal forces at the slaved
    DOFs) work on the second derivative of the rotation (``fe_core.finite_rotation``).
    """
    from .preload import PreloadParams, build_preload
    q = np.asarray(state.q, dtype=float)
    if not np.any(q):
        return None, None
    setup = build_preload(mesh, materials, palm_arm, joints, contact,
                          PreloadParams(pressure_order=state.pressure_order,
                                        contact_nodes=state.contact_nodes,
                                        element=state.element))
    prob = setup.problem
    if prob.rotations is None:
        return None, None
    prob._forces(q, 0.0, False)
    f = prob.last_full_residual
    n = max(s.stop for s in setup.layout.values())   # free FE DOFs + joint coordinates
    Tcorr = prob.rotations.jacobian_correction(q)[:setup.n_fe, :n].tocsr()
    Krot = prob.rotations.geometric_stiffness(q, f)[:n, :n].tocsr()
    return Tcorr, Krot


def preloaded_contact_springs(points_current: np.ndarray, node_ids: np.ndarray,
                              areas: np.ndarray, layer: jt.CoveringLayer,
                              normal_force_N: np.ndarray, radius_m: float,
                              tangential_ratio: float | None = None) -> dict:
    """Spring data (``fe_core.joints.contact_springs`` layout) of nodes sticking at the
    deformed positions, with the curvature term −(t_N/r)(P⊥ − n nᵀ) in ``K`` (not in ``C``).

    points_current (N, 3) m; node_ids (k,); areas (N,) reference tributary areas (m²);
    normal_force_N (k,) t_N at the base state.
    """
    cs = jt.contact_springs(points_current, node_ids, areas, layer, tangential_ratio)
    x = np.asarray(points_current)[cs["node_ids"]]
    r = np.linalg.norm(x[:, :2], axis=1)
    n = cs["normals"]
    Pp = np.diag([1.0, 1.0, 0.0])
    curv = (np.asarray(normal_force_N, float) / r)[:, None, None] * (
        Pp[None] - n[:, :, None] * n[:, None, :])
    cs = dict(cs)
    cs["K"] = cs["K"] - curv
    cs["t_N"] = np.asarray(normal_force_N, float)
    cs["radius_m"] = radius_m
    return cs


def bonded_layer_springs(cs: dict, points_current: np.ndarray, areas: np.ndarray,
                         handle_radius_m: float, layer: jt.CoveringLayer,
                         bulk_Pa: float) -> dict:
    """``cs`` (``preloaded_contact_springs``) with ``K`` and ``C`` (3k, 3k) of the bonded
    covering layer instead of per-node springs: K = K_L − the same curvature blocks, C =
    β_c K_L + α_c ρ_c A_i t I (the covering's Rayleigh constants, as for the springs)."""
    from .covering_layer import bonded_layer_stiffness
    ids = np.asarray(cs["node_ids"])
    K_L = bonded_layer_stiffness(np.asarray(points_current)[ids], np.asarray(areas)[ids],
                                 handle_radius_m, layer.thickness_m, layer.mu_Pa, bulk_Pa)
    k = ids.size
    n = cs["normals"]
    Pp = np.diag([1.0, 1.0, 0.0])
    curv = (np.asarray(cs["t_N"], float) / cs["radius_m"])[:, None, None] * (
        Pp[None] - n[:, :, None] * n[:, None, :])
    K = K_L.copy()
    C = layer.beta_s * K_L
    for i in range(k):
        K[3 * i:3 * i + 3, 3 * i:3 * i + 3] -= curv[i]
        C[3 * i:3 * i + 3, 3 * i:3 * i + 3] += layer.alpha_per_s * cs["mass"][i] * np.eye(3)
    out = dict(cs)
    out["K"], out["C"] = K, C
    out["k_n"] = np.einsum("ki,kij,kj->k", n, K_L.reshape(k, 3, k, 3)[np.arange(k), :,
                                                                      np.arange(k), :], n)
    return out


def _dense_on_dofs(n_dof: int, dofs: np.ndarray, M: np.ndarray) -> sp.csr_matrix:
    """Sparse (n_dof, n_dof) holding the dense (3k, 3k) ``M`` at the DOF triplets (k, 3)."""
    d = np.asarray(dofs).ravel()
    return sp.csr_matrix((np.asarray(M).ravel(), (np.repeat(d, d.size), np.tile(d, d.size))),
                         shape=(n_dof, n_dof))


def _dense_column_on_dofs(n_dof: int, dofs: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Dense (n_dof, 3): the force per unit handle translation, Σ_j M[:, 3j + b] at the rows."""
    B = np.zeros((n_dof, 3))
    M = np.asarray(M)
    np.add.at(B, np.asarray(dofs).ravel(), M.reshape(M.shape[0], -1, 3).sum(axis=1))
    return B


def linearise(state: PreloadState, mesh, materials: Mapping,
              palm_arm: PalmArmParams = PalmArmParams(), joints: JointParams = JointParams(),
              contact: CoveringSpringParams = CoveringSpringParams(),
              contact_nodes: Literal["active", "tied"] = "active",
              rayleigh_volumetric: bool = True,
              covering: Literal["winkler", "bonded_layer"] = "winkler",
              covering_bulk_Pa: float | None = None) -> SecondOrderModel:
    """SecondOrderModel of small vibrations about ``state`` (see the module docstring).

    contact_nodes: 'active' — the preload's candidate nodes with t_N > 0 (the grip model);
    'tied' — the mesh's 'contact' set tied as in ``fe_core.model`` (t_N from the state where
    the node is a candidate, else 0).
    covering: 'winkler' — each contact node on its own spring k_n n nᵀ + k_t (I − n nᵀ) (the
    preload's penalty law; what the pipeline uses); 'bonded_layer' — the nodes on the
    covering as the nearly incompressible layer bonded to the handle
    (``fe_core.covering_layer.bonded_layer_stiffness`` couples every pair of contact nodes
    through it), shear modulus μ_c of ``contact``, bulk modulus ``covering_bulk_Pa`` (2/D1 of
    Table 1's covering when ``materials`` has it). Not yet a configuration choice: it costs a
    layer factorisation and 3 back-substitutions per contact node (136–174 s on the coarse
    30 N state, against 5 s for the springs), and how far its result depends on the load
    bumps' width is not measured. Measured there (``bench/bench_covering_layer.py --effect``):
    distal resonance +14 %, middle −27 % (its peak changes mode), peak T −1 / +13 / +5 %
    against the springs.
    """
    t0 = time.perf_counter()
    if state.mesh_hash and hasattr(mesh, "content_hash") and mesh.content_hash() != state.mesh_hash:
        raise ValueError("the PreloadState was computed on a different mesh")
    if covering not in ("winkler", "bonded_layer"):
        raise ValueError(f"covering must be 'winkler' or 'bonded_layer', got {covering!r}")
    if "covering" in materials and isinstance(materials["covering"], MooneyRivlin):
        if covering_bulk_Pa is None:
            covering_bulk_Pa = 2.0 / materials["covering"].D1_per_Pa
        contact = CoveringSpringParams.from_covering(
            materials["covering"], normal_modulus_factor=contact.normal_modulus_factor,
            tangential_ratio=contact.tangential_ratio, thickness_m=contact.thickness_m)
    fe = preloaded_fe(mesh, materials, state.displacement_m, rayleigh_volumetric,
                      pressure_order=state.pressure_order, element=state.element)
    t1 = time.perf_counter()
    view = SimpleNamespace(points=mesh.points, skin_facets=mesh.skin_facets,
                           node_sets=dict(mesh.node_sets, contact=np.zeros(0, dtype=np.int64)),
                           joints=mesh.joints, covering_thickness_m=mesh.covering_thickness_m)
    T_corr, K_rot = finite_rotation_terms(state, mesh, materials, palm_arm, joints, contact)
    base = reduce_model(view, fe, palm_arm, joints, contact, T_correction=T_corr)
    T = base.meta["T"]
    n_fe = base.meta["n_fe"]

    # --- contact springs at the deformed state ---------------------------------------------
    if state.contact_nodes == "p2" and contact_nodes == "active":
        from .preload import skin_p2
        from .solid_element import scalar_basis
        skin = skin_p2(mesh, scalar_basis(skfem_mesh(mesh), state.element, 0))
        pts, areas = skin.points_m, skin.areas_m2
    else:
        pts = np.asarray(mesh.points, dtype=float)
        areas = jt.nodal_tributary_areas(pts, mesh.skin_facets)
    xcur = pts + np.asarray(state.displacement_m).reshape(-1, 3)[:len(pts)]
    cand = np.asarray(state.contact_node_ids, dtype=int)
    tN_cand = np.asarray(state.contact_normal_force_N, dtype=float)
    if contact_nodes == "active":
        sel = tN_cand > 0
        ids, tN = cand[sel], tN_cand[sel]
    elif contact_nodes == "tied":
        ids = np.asarray(mesh.node_sets["contact"], dtype=int)
        lookup = dict(zip(cand.tolist(), tN_cand.tolist()))
        tN = np.array([lookup.get(i, 0.0) for i in ids.tolist()])
    else:
        raise ValueError(f"contact_nodes must be 'active' or 'tied', got {contact_nodes!r}")
    layer = contact.layer(mesh.covering_thickness_m)
    cs = preloaded_contact_springs(xcur, ids, areas, layer, tN,
                                   mesh.handle_radius_m + mesh.covering_thickness_m,
                                   contact.tangential_ratio)
    # vector DOF = 3·node + component for every node, midpoints (and CCR face centroids)
    # included (preloaded_fe)
    cdofs = 3 * np.asarray(cs["node_ids"])[:, None] + np.arange(3)
    if covering == "bonded_layer" and cs["node_ids"].size:
        cs = bonded_layer_springs(cs, xcur, areas, mesh.handle_radius_m, layer,
                                  covering_bulk_Pa)
        Kc, Cc = (_dense_on_dofs(n_fe, cdofs, cs[k]) for k in ("K", "C"))
        B_K, B_C = (B + np.asarray(T.T @ _dense_column_on_dofs(n_fe, cdofs, cs[k]))
                    for B, k in ((base.B_K, "K"), (base.B_C, "C")))
    else:
        Kc = jt.block_diagonal_on_dofs(n_fe, cdofs, cs["K"])
        Cc = jt.block_diagonal_on_dofs(n_fe, cdofs, cs["C"])
        B_K = base.B_K + np.asarray(T.T @ jt.block_column_on_dofs(n_fe, cdofs, cs["K"]))
        B_C = base.B_C + np.asarray(T.T @ jt.block_column_on_dofs(n_fe, cdofs, cs["C"]))
    K0 = base.K0 + T.T @ Kc @ T
    if K_rot is not None:
        K0 = K0 + K_rot
    C = base.C + T.T @ Cc @ T

    # one sparsity pattern again (PARDISO analysis reuse over the sweep)
    n = base.n_dof
    mats = [base.M, C, K0] + [Kd for Kd, _ in base.K_visco]
    P, data = common_pattern(mats)
    on_P = [sp.csr_matrix((d, P.indices.copy(), P.indptr.copy()), shape=(n, n)) for d in data]
    meta = dict(base.meta)
    meta["contact"] = {k: cs[k] for k in ("node_ids", "normals", "k_n", "k_t", "mass", "t_N")} \
        | {"areas": areas[cs["node_ids"]], "points_m": xcur[cs["node_ids"]], "layer": layer,
           "mode": contact_nodes, "covering": covering}
    meta["contact_force"] = contact_force_operator(T, cdofs, cs)
    meta["preload"] = {"grip_force_N": state.grip_force_N,
                       "moment_scale_Nm": state.moment_scale_Nm,
                       "moments_Nm": state.moments_Nm, "n_in_contact": int(ids.size)}
    meta["timings_s"] = dict(base.meta["timings_s"], tangents=t1 - t0,
                             total=time.perf_counter() - t0)
    return SecondOrderModel(M=on_P[0], C=on_P[1], K0=on_P[2],
                            K_visco=tuple((Kd, w) for Kd, (_, w) in zip(on_P[3:], base.K_visco)),
                            B_K=B_K, B_C=B_C, Cp=base.Cp, B_M=base.B_M,
                            input_names=base.input_names, output_names=base.output_names,
                            meta=meta)
