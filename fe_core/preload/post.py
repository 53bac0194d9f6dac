"""Post-processing of a converged grip: strains, distortion, skin overclosure, joint rotations,
element pressures and contact-node positions."""
from __future__ import annotations

import numpy as np

from ..hyperelastic import ElementGroup, deformation_gradient, mean_pressure
from .params import JOINT_ORDER
from .problem import p2_node_segment, skin_p2


def min_principal_log_strain(group: ElementGroup, u: np.ndarray) -> np.ndarray:
    """Per element the smallest principal logarithmic strain ln λ_min = ½ ln eig_min(FᵀF)
    over its quadrature points (negative in compression)."""
    F = deformation_gradient(group, u)
    C = np.swapaxes(F, -1, -2) @ F
    ev = np.linalg.eigvalsh(C)[..., 0]
    return 0.5 * np.log(ev.min(axis=1))


def _deformation_gradient_on_mesh(mesh, displacement_m: np.ndarray, intorder: int) -> np.ndarray:
    """F (E, Q, 3, 3) of the P2 or CCR displacement field (DOF 3·node + component on
    scikit-fem's numbering, as ``PreloadState.displacement_m``; the element is told by its
    length, ``fe_core.solid_element.element_of_size``) at degree-``intorder`` quadrature
    points."""
    from ..mesh import to_skfem
    from ..solid_element import element_of_size, scalar_basis
    sm = to_skfem(mesh)
    u = np.asarray(displacement_m, dtype=float)
    basis = scalar_basis(sm, element_of_size(sm, u.size), intorder, vector=True)
    G = basis.interpolate(u).grad                  # (3, 3, E, Q): ∂u_i/∂X_J
    F = np.eye(3)[:, :, None, None] + G
    return np.moveaxis(F, (0, 1), (-2, -1))


def _skin_basis(mesh, n_dof: int, intorder: int = 0):
    """Scalar basis (P2 or CCR, by the displacement length ``n_dof``) for ``skin_p2``."""
    from ..mesh import to_skfem
    from ..solid_element import element_of_size, scalar_basis
    sm = to_skfem(mesh)
    return scalar_basis(sm, element_of_size(sm, n_dof), intorder)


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
    basis = _skin_basis(mesh, np.size(displacement_m), 1)
    skin = skin_p2(mesh, basis)
    nodes = np.unique(skin.facets)
    u = np.asarray(displacement_m, dtype=float).reshape(-1, 3)
    if u.shape[0] != basis.N:
        raise ValueError(f"displacement has {u.shape[0]} nodes, the P2 mesh {basis.N}")
    x = skin.points_m[nodes] + u[nodes]
    R = mesh.handle_radius_m + mesh.covering_thickness_m
    over = R - np.hypot(x[:, 0], x[:, 1])
    vert = nodes < len(mesh.points)
    # CCR: the face-centroid nodes count with the midpoints (the non-vertex skin nodes)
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


def contact_node_positions(mesh, state) -> tuple[np.ndarray, np.ndarray]:
    """(current positions (k, 3) m, segment index (k,)) of a state's contact candidates, for
    either contact-node set (P2 midpoints included when ``state.contact_nodes == 'p2'``)."""
    basis = _skin_basis(mesh, np.size(state.displacement_m))
    ids = np.asarray(state.contact_node_ids, dtype=int)
    pts = skin_p2(mesh, basis).points_m
    u = np.asarray(state.displacement_m, dtype=float).reshape(-1, 3)
    return pts[ids] + u[ids], p2_node_segment(mesh, basis)[ids]
