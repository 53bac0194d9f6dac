"""The linear hybrid finger model: FE finger + joints + palm/arm mass + contact springs.

``build_linear_model(mesh, materials, palm_arm, joints, contact, order)`` returns a
``SecondOrderModel`` in absolute coordinates about the undeformed grip pose (no preload):

    [K(ω) + iω C − ω² M] q = (B_K + iω B_C) u_h,      y = Cp q

Reduced DOF vector q (the layout is also in ``model.meta['layout']``)::

    q = [ u_free (n_free)  FE DOFs not on a joint end face, in the FE (scikit-fem) order
          u_M    (3)       palm/arm mass M translation (m)                       n_free + 0..2
          φ_mcp  (1)       MCP flexion of the proximal segment rel. to the palm (rad)  + 3
         [φ_abd  (1)       MCP abduction, only if JointParams.mcp_abduction_free]
          r_pip  (6)       PIP apex [u, θ] of the proximal segment's end face (m, rad)
          φ_pip  (1)       PIP flexion, middle relative to proximal (rad)
          r_dip  (6)       DIP apex [u, θ] of the middle segment's end face (m, rad)
          φ_dip  (1)       DIP flexion, distal relative to middle (rad) ]

Full FE displacements are u_fe = T q (``nodal_displacements``). Every FE operator is reduced
as Tᵀ A T; joint springs/dashpots sit on the φ DOFs, the palm mass and its links on u_M (see
``fe_core.joints`` for the kinematics and the contact springs).

Damping: the material Rayleigh terms (α_g M_g + β_g K_g, from ``fe_core.assembly``) are in
absolute coordinates, as in a direct steady-state solve with a moving handle (α M damps
absolute velocity; for the soft tissues α = 0 except the proximal segment's 20 1/s). The
contact springs, the joint dashpots and D_L act on relative motion, the ground dashpots on u_M.

Outputs (``Cp`` rows): ``distal_x, distal_y, distal_z, middle_*, proximal_*`` the displacement
of the dorsal points (mean of the node set ``dorsal_<segment>``, normally one node), then
``palm_x, palm_y, palm_z``. The contact force, which has a handle feedthrough, is provided by
``contact_force`` from ``meta['contact_force']``; the dorsal line selector for the location
map is ``meta['dorsal_line']``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Mapping

import numpy as np
import scipy.sparse as sp

from lumped.params import PalmArmParams

from . import joints as jt
from .geometry import SEGMENTS
from .linear_model import SecondOrderModel, sequence_of_names
from .materials import LinearElastic, MooneyRivlin


# ----------------------------------------------------------------------------------------------
# Parameters
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class JointParams:
    """Table 2 rotational spring-dashpots: k in N·m/rad, d in N·m·s/rad.

    ``fingervib.config`` loads it directly from the ``[joints]`` table.
    The MCP abduction pair is used only when ``mcp_abduction_free`` (the paper constrains
    abduction in the grip posture, so the default eliminates it).
    """
    dip_k_flex_Nm_per_rad: float = 0.01
    dip_d_flex_Nms_per_rad: float = 0.05
    pip_k_flex_Nm_per_rad: float = 0.01
    pip_d_flex_Nms_per_rad: float = 0.05
    mcp_k_flex_Nm_per_rad: float = 0.01
    mcp_d_flex_Nms_per_rad: float = 0.05
    mcp_k_abd_Nm_per_rad: float = 0.01
    mcp_d_abd_Nms_per_rad: float = 0.05
    mcp_abduction_free: bool = False


@dataclass(frozen=True)
class CoveringSpringParams:
    """Covering of the rigid handle as linear tie springs (see ``fe_core.joints``).

    Defaults are Table 1's Sorbothane: μ_c = 2 (C10 + C01) = 2 (448 407 + 563) Pa, ρ = 1500,
    Rayleigh α = 100 1/s, β = 2.5e-5 s. E_eff = normal_modulus_factor · μ_c: 3 is the uniaxial
    modulus of an incompressible layer with free lateral surfaces (2.69 MPa), the lower bound of
    a thin layer's compression modulus; the constrained modulus K + 4μ/3 (2 GPa with D1 = 1e-9)
    would hold only for a laterally confined layer. The covering bonded to the handle lies in
    between: measured under the preloaded contact forces, a uniform factor of ~11
    (``bench/bench_covering_layer.py``). The unpreloaded skin (μ ≈ 3.4 kPa) is
    ~260× softer in shear than the covering, so the choice hardly changes the finger's response. tangential_ratio None → k_t = μ_c A/t
    (ratio 1/3, the layer's own shear stiffness: sticking contact). thickness_m None → the
    mesh's ``covering_thickness_m``.
    """
    covering_mu_Pa: float = 2.0 * (448407.0 + 563.0)
    covering_density_kg_m3: float = 1500.0
    covering_alpha_per_s: float = 100.0
    covering_beta_s: float = 2.5e-5
    normal_modulus_factor: float = 3.0
    tangential_ratio: float | None = None
    thickness_m: float | None = None

    @classmethod
    def from_covering(cls, covering: MooneyRivlin, **kw) -> "CoveringSpringParams":
        """From the covering's Mooney–Rivlin material (e.g. ``config.materials.covering``)."""
        return cls(covering_mu_Pa=2.0 * (covering.C10_Pa + covering.C01_Pa),
                   covering_density_kg_m3=covering.density_kg_m3,
                   covering_alpha_per_s=covering.rayleigh.alpha_per_s,
                   covering_beta_s=covering.rayleigh.beta_s, **kw)

    def layer(self, mesh_thickness_m: float) -> jt.CoveringLayer:
        t = self.thickness_m if self.thickness_m is not None else mesh_thickness_m
        if not t > 0:
            raise ValueError(f"covering thickness must be positive, got {t}")
        return jt.CoveringLayer(mu_Pa=self.covering_mu_Pa,
                                E_eff_Pa=self.normal_modulus_factor * self.covering_mu_Pa,
                                thickness_m=t, density_kg_m3=self.covering_density_kg_m3,
                                alpha_per_s=self.covering_alpha_per_s,
                                beta_s=self.covering_beta_s)


# ----------------------------------------------------------------------------------------------
# Joint layout
# ----------------------------------------------------------------------------------------------

# reference points (columns of the coupling transform), their end-face node set and joint
REFERENCE_POINTS = (
    ("dip_distal", "end_dip_distal", "dip"),
    ("dip_middle", "end_dip_middle", "dip"),
    ("pip_middle", "end_pip_middle", "pip"),
    ("pip_proximal", "end_pip_proximal", "pip"),
    ("mcp_proximal", "end_mcp_proximal", "mcp"),
)


def joint_layout(mcp_abduction_free: bool = False) -> dict[str, slice]:
    """Slices of the joint coordinates g (appended after the free FE DOFs)."""
    names = [("palm", 3), ("mcp_flex", 1)]
    if mcp_abduction_free:
        names.append(("mcp_abd", 1))
    names += [("pip_ref", 6), ("pip_flex", 1), ("dip_ref", 6), ("dip_flex", 1)]
    out, i = {}, 0
    for n, k in names:
        out[n] = slice(i, i + k)
        i += k
    return out


def joint_transform(frames: Mapping, layout: Mapping[str, slice]) -> np.ndarray:
    """J (30, n_g): reference-point [u, θ] (in REFERENCE_POINTS order) from joint coords g.

    Hinges: the middle segment's PIP point follows the proximal one plus φ_pip about the PIP
    flexion axis, the distal DIP point the middle one plus φ_dip; MCP: u = u_M, θ = φ n.
    """
    n_g = max(s.stop for s in layout.values())
    J = np.zeros((6 * len(REFERENCE_POINTS), n_g))
    rp = {name: 6 * i for i, (name, _, _) in enumerate(REFERENCE_POINTS)}

    def put(name, rows6, cols, block):
        J[rp[name]:rp[name] + 6][:, cols] = block[rows6]

    for joint, master, child in (("pip", "pip_proximal", "pip_middle"),
                                 ("dip", "dip_middle", "dip_distal")):
        H = jt.hinge_transform(frames[joint].flexion_axis)
        cols = np.r_[np.arange(layout[f"{joint}_ref"].start, layout[f"{joint}_ref"].stop),
                     layout[f"{joint}_flex"].start]
        put(master, slice(0, 6), cols, H)
        put(child, slice(6, 12), cols, H)
    mcp = frames["mcp"]
    abd = getattr(mcp, "abduction_axis", None) if "mcp_abd" in layout else None
    if "mcp_abd" in layout and abd is None:
        raise ValueError("mcp_abduction_free needs joints['mcp'].abduction_axis")
    U = jt.universal_on_point_mass_transform(mcp.flexion_axis, abd)
    cols = np.r_[np.arange(3), layout["mcp_flex"].start,
                 [layout["mcp_abd"].start] if "mcp_abd" in layout else []].astype(int)
    put("mcp_proximal", slice(0, 6), cols, U)
    return J


# ----------------------------------------------------------------------------------------------
# FE helpers
# ----------------------------------------------------------------------------------------------

def skfem_mesh(mesh):
    """scikit-fem MeshTet of a FingerMesh (node numbering kept)."""
    from skfem import MeshTet
    return MeshTet(np.ascontiguousarray(np.asarray(mesh.points, dtype=float).T),
                   np.ascontiguousarray(np.asarray(mesh.tets, dtype=np.int64).T))


def face_coupling(basis, nodes: np.ndarray, name: str, ref_point: np.ndarray) -> jt.RigidCoupling:
    """All DOFs of an end-face node set slaved to ``ref_point``.

    P1: the nodes' DOFs. P2: also the edge-midpoint DOFs of edges whose two end nodes are in
    the set (those edges lie on the face), so the whole face moves rigidly. CCR
    (``fe_core.solid_element``): also the face-centroid DOFs of the facets whose three nodes
    are in the set. The CCR basis is nodal at those 15 points, so a rigid motion is the field
    with every coupled DOF at the rigid motion of its location (``doflocs``); leaving the face
    DOFs free would let the face bubble deform a "rigid" face.
    """
    from .assembly import dof_components
    nodes = np.unique(np.asarray(nodes, dtype=np.int64))
    if nodes.size < 3:
        raise ValueError(f"end face {name!r} has {nodes.size} nodes; need ≥ 3 non-collinear")
    dofs = [basis.nodal_dofs[:, nodes].T.ravel()]
    if basis.edge_dofs.size:
        inset = np.zeros(basis.mesh.nvertices, dtype=bool)
        inset[nodes] = True
        e = np.flatnonzero(inset[basis.mesh.edges].all(axis=0))
        dofs.append(basis.edge_dofs[:, e].T.ravel())
    if basis.facet_dofs.size:
        inset = np.zeros(basis.mesh.nvertices, dtype=bool)
        inset[nodes] = True
        fa = np.flatnonzero(inset[basis.mesh.facets].all(axis=0))
        dofs.append(basis.facet_dofs[:, fa].T.ravel())
    dofs = np.concatenate(dofs)
    return jt.RigidCoupling(name, dofs, dof_components(basis)[dofs],
                            np.asarray(basis.doflocs[:, dofs].T), np.asarray(ref_point, float))


def _point_selector(n_fe: int, node_dofs: np.ndarray) -> sp.csr_matrix:
    """(3, n_fe): mean x, y, z displacement of the nodes whose DOF triplets are given."""
    nd = np.atleast_2d(node_dofs)
    k = nd.shape[0]
    rows = np.tile([0, 1, 2], k)
    return sp.csr_matrix((np.full(3 * k, 1.0 / k), (rows, nd.ravel())), shape=(3, n_fe))


# ----------------------------------------------------------------------------------------------
# Assembly of the reduced model
# ----------------------------------------------------------------------------------------------

def build_linear_model(mesh, materials: Mapping[str, LinearElastic | MooneyRivlin],
                       palm_arm: PalmArmParams = PalmArmParams(),
                       joints: JointParams = JointParams(),
                       contact: CoveringSpringParams = CoveringSpringParams(),
                       order: int = 1, volumetric: str = "mean",
                       rayleigh_volumetric: bool = True) -> SecondOrderModel:
    """Assemble the FE finger (``fe_core.assembly``) and reduce it with joints, palm, contact.

    materials: group name → material for every group present in ``mesh.group_names``
    (extra keys such as ``cylinder``/``covering`` are ignored). ``volumetric``/
    ``rayleigh_volumetric`` are passed to ``fe_core.assembly.assemble`` ('mean' is the
    locking-free P2–P0 volumetric term for P2 and identical to 'full' for P1).
    """
    from .assembly import assemble
    t0 = time.perf_counter()
    used = {g: materials[g] for g in mesh.group_names if g in materials}
    fe = assemble(skfem_mesh(mesh), mesh.element_group, mesh.group_names, used, order=order,
                  volumetric=volumetric, rayleigh_volumetric=rayleigh_volumetric)
    t1 = time.perf_counter()
    model = reduce_model(mesh, fe, palm_arm, joints, contact)
    model.meta["timings_s"].update(assembly=t1 - t0, total=time.perf_counter() - t0)
    return model


def reduce_model(mesh, fe, palm_arm: PalmArmParams = PalmArmParams(),
                 joints: JointParams = JointParams(),
                 contact: CoveringSpringParams = CoveringSpringParams(),
                 T_correction: sp.spmatrix | None = None) -> SecondOrderModel:
    """Build the SecondOrderModel from assembled FE operators ``fe`` (an ``AssembledFE``).

    T_correction (n_fe, n) is added to the kinematic map T: the finite-rotation term ∂N/∂q of
    a rotated base state (``fe_core.finite_rotation``), so that the vibration moves each end
    face rigidly about its *rotated* position.

    K0 = Tᵀ (K_elastic + K_vol + K_c) T + joint springs + K_ground + K_L
    C  = Tᵀ (C_rayleigh + C_c) T + joint dashpots + D_ground + D_L
    M  = Tᵀ M T + m_M I (on u_M);  K_visco = ((Tᵀ K_dev,g T, w_g), ...)
    B_K = Tᵀ B_c,K + K_L (rows u_M),  B_C = Tᵀ B_c,C + D_L (rows u_M)
    """
    from .assembly import dof_components
    t0 = time.perf_counter()
    basis = fe.basis
    n_fe = fe.n_dof
    pts = np.asarray(mesh.points, dtype=float)
    node_dofs = basis.nodal_dofs.T  # (N, 3)
    frames = mesh.joints

    # --- kinematic coupling and joint coordinates ------------------------------------------
    couplings = [face_coupling(basis, mesh.node_sets[ns], name, frames[j].origin)
                 for name, ns, j in REFERENCE_POINTS]
    Tc, free = jt.rigid_coupling_transform(n_fe, couplings)
    n_free = free.size
    layout = joint_layout(joints.mcp_abduction_free)
    J = joint_transform(frames, layout)
    n_g = J.shape[1]
    Tj = sp.block_diag([sp.identity(n_free, format="csr"), sp.csr_matrix(J)], format="csr")
    T = (Tc @ Tj).tocsr()
    if T_correction is not None:
        if T_correction.shape != T.shape:
            raise ValueError(f"T_correction shape {T_correction.shape} != T {T.shape}")
        T = (T + T_correction).tocsr()
    n = n_free + n_g
    gi = {k: np.arange(s.start, s.stop) + n_free for k, s in layout.items()}

    def red(A):
        return (T.T @ A @ T).tocsr()

    # --- contact springs on the skin nodes (relative to the rigid handle) -------------------
    areas = jt.nodal_tributary_areas(pts, mesh.skin_facets)
    cs = jt.contact_springs(pts, mesh.node_sets["contact"], areas,
                            contact.layer(mesh.covering_thickness_m), contact.tangential_ratio)
    cdofs = node_dofs[cs["node_ids"]]
    Kc = jt.block_diagonal_on_dofs(n_fe, cdofs, cs["K"])
    Cc = jt.block_diagonal_on_dofs(n_fe, cdofs, cs["C"])
    BKc = jt.block_column_on_dofs(n_fe, cdofs, cs["K"])
    BCc = jt.block_column_on_dofs(n_fe, cdofs, cs["C"])

    # --- lumped parts in the joint coordinates ----------------------------------------------
    palm_point = np.asarray(frames["mcp"].origin, dtype=float)
    links = jt.palm_link_matrices(palm_arm, palm_point)
    rows, cols, kv, dv, mv = [], [], [], [], []

    def add(idx, Kb, Db, Mb=None):
        ii, jj = np.meshgrid(idx, idx, indexing="ij")
        rows.append(ii.ravel())
        cols.append(jj.ravel())
        kv.append(np.asarray(Kb, float).ravel())
        dv.append(np.asarray(Db, float).ravel())
        mv.append(np.zeros(ii.size) if Mb is None else np.asarray(Mb, float).ravel())

    add(gi["palm"], links["K_ground"] + links["K_L"], links["D_ground"] + links["D_L"],
        palm_arm.mass_kg * np.eye(3))
    for key, k, d in (("mcp_flex", joints.mcp_k_flex_Nm_per_rad, joints.mcp_d_flex_Nms_per_rad),
                      ("mcp_abd", joints.mcp_k_abd_Nm_per_rad, joints.mcp_d_abd_Nms_per_rad),
                      ("pip_flex", joints.pip_k_flex_Nm_per_rad, joints.pip_d_flex_Nms_per_rad),
                      ("dip_flex", joints.dip_k_flex_Nm_per_rad, joints.dip_d_flex_Nms_per_rad)):
        if key in gi:
            add(gi[key], [[k]], [[d]])
    r, c = np.concatenate(rows), np.concatenate(cols)
    lump = {name: sp.csr_matrix((np.concatenate(v), (r, c)), shape=(n, n))
            for name, v in (("K", kv), ("D", dv), ("M", mv))}

    M = red(fe.M) + lump["M"]
    K0 = red(fe.K_elastic + fe.K_vol + Kc) + lump["K"]
    C = red(fe.C_rayleigh + Cc) + lump["D"]
    K_visco = tuple((red(Kd), w) for Kd, w in fe.viscoelastic_terms())

    B_K = np.asarray(T.T @ BKc)
    B_C = np.asarray(T.T @ BCc)
    B_K[gi["palm"]] += links["K_L"]
    B_C[gi["palm"]] += links["D_L"]

    # one sparsity pattern for M, C, K0 and the K_visco parts (PARDISO analysis reuse)
    from .solvers import common_pattern
    mats = [M, C, K0] + [Kd for Kd, _ in K_visco]
    P, data = common_pattern(mats)
    on_P = [sp.csr_matrix((d, P.indices.copy(), P.indptr.copy()), shape=(n, n)) for d in data]
    M, C, K0 = on_P[:3]
    K_visco = tuple((Kd, w) for Kd, (_, w) in zip(on_P[3:], K_visco))

    # --- outputs ----------------------------------------------------------------------------
    sel = [_point_selector(n_fe, node_dofs[np.asarray(mesh.node_sets[f"dorsal_{s}"])]) @ T
           for s in SEGMENTS]
    palm_sel = sp.csr_matrix((np.ones(3), (np.arange(3), gi["palm"])), shape=(3, n))
    Cp = sp.vstack(sel + [palm_sel], format="csr")
    output_names = sequence_of_names(SEGMENTS + ("palm",))

    line_nodes = np.asarray(mesh.node_sets.get("dorsal_line", np.zeros(0, int)), dtype=int)
    line_Cp = None
    if line_nodes.size:
        ld = node_dofs[line_nodes].ravel()
        line_Cp = (sp.csr_matrix((np.ones(ld.size), (np.arange(ld.size), ld)),
                                 shape=(ld.size, n_fe)) @ T).tocsr()

    meta = {
        "T": T, "free_dofs": free, "n_fe": n_fe, "node_dofs": node_dofs, "order": fe.order,
        "dof_components": dof_components(basis),
        "layout": {k: slice(s.start + n_free, s.stop + n_free) for k, s in layout.items()},
        "reference_points": {c.name: c.ref_point for c in couplings},
        "palm_links": links,
        "contact": {k: cs[k] for k in ("node_ids", "normals", "k_n", "k_t", "mass")}
        | {"areas": areas[cs["node_ids"]], "layer": contact.layer(mesh.covering_thickness_m)},
        "contact_force": contact_force_operator(T, cdofs, cs),
        "dorsal_line": {"nodes": line_nodes, "Cp": line_Cp},
        "timings_s": {"reduction": time.perf_counter() - t0},
    }
    return SecondOrderModel(M=M, C=C, K0=K0, K_visco=K_visco, B_K=B_K, B_C=B_C, Cp=Cp,
                            output_names=output_names, meta=meta)


# ----------------------------------------------------------------------------------------------
# Contact force and field recovery
# ----------------------------------------------------------------------------------------------

CONTACT_FORCE_NAMES = ("grip_normal", "contact_force_x", "contact_force_y", "contact_force_z")


def contact_force_operator(T: sp.csr_matrix, cdofs: np.ndarray, cs: Mapping) -> dict:
    """Linear functionals of the contact springs' force on the finger (N).

    Rows ``CONTACT_FORCE_NAMES``: grip_normal = Σ_i n_i·f_i (compression of the covering,
    positive when the skin presses on the handle); contact_force_* = Σ_i f_i (the springs'
    total force on the finger, i.e. minus the force on the handle), with the spring forces
    f = K (u_h − u) on the contact nodes' DOF triplets ``cdofs`` (k, 3). ``cs["K"]``, ``cs["C"]``
    are per-node blocks (k, 3, 3) or, for a covering that couples the nodes
    (``fe_core.covering_layer.bonded_layer_stiffness``), full (3k, 3k) matrices. For a block
    K_i = k_n n nᵀ + k_t (I − n nᵀ) − (t_N/r)(P⊥ − n nᵀ), n_iᵀ K_i = k_n n_iᵀ (n ⊥ the axis).
    With the covering's damping, F(ω) = (CK + iω CC) q + (DK + iω DC) u_h.
    """
    n_fe = T.shape[0]
    k = len(cs["normals"])
    S = np.zeros((4, 3 * k))                     # grip_normal and the x, y, z sums
    S[0] = np.asarray(cs["normals"]).ravel()
    for a in range(3):
        S[1 + a, a::3] = 1.0
    rep = S[1:].T                                # (3k, 3): the handle's motion at every node

    def matrix(m):
        m = np.asarray(m)
        if m.ndim == 2:
            return m
        return sp.block_diag(list(m), format="csr") if len(m) else sp.csr_matrix((0, 0))

    def fe_rows(m):
        R = np.zeros((4, n_fe))
        np.add.at(R.T, np.asarray(cdofs).ravel(), -np.asarray((matrix(m).T @ S.T)))
        return R

    def feed(m):
        return np.asarray(S @ (matrix(m) @ rep))

    CK = sp.csr_matrix(fe_rows(cs["K"])) @ T
    CC = sp.csr_matrix(fe_rows(cs["C"])) @ T
    return {"names": CONTACT_FORCE_NAMES, "CK": CK.tocsr(), "CC": CC.tocsr(),
            "DK": feed(cs["K"]), "DC": feed(cs["C"])}


def contact_force(model: SecondOrderModel, q: np.ndarray, u_h: np.ndarray,
                  omega: float = 0.0) -> np.ndarray:
    """Contact forces (4,) or (4, m) for reduced displacements q (n,) or (n, m) and handle
    displacement u_h (3,) or (3, m), at angular frequency ω (rad/s; 0 → springs only)."""
    op = model.meta["contact_force"]
    A = op["CK"] + 1j * omega * op["CC"] if omega else op["CK"]
    D = op["DK"] + 1j * omega * op["DC"] if omega else op["DK"]
    return A @ q + D @ u_h


def nodal_displacements(model: SecondOrderModel, q: np.ndarray) -> np.ndarray:
    """Full nodal displacement field (N, 3) (or (N, 3, m)) from reduced DOFs q (n,) or (n, m).

    u_fe = T q; for P2 only the vertex DOFs are returned (the mesh nodes, for VTU export).
    """
    u = model.meta["T"] @ q
    nd = model.meta["node_dofs"]
    return u[nd]


def joint_coordinates(model: SecondOrderModel, q: np.ndarray) -> dict[str, np.ndarray]:
    """Named joint coordinates of q: palm (3) m, mcp_flex rad, pip_ref [u, θ], … (see layout)."""
    return {k: q[s] for k, s in model.meta["layout"].items()}
