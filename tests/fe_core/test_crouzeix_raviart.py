"""The soft tissue on the 3-D Crouzeix–Raviart element (P2 + face and cell bubbles, linear
discontinuous pressure; ``fe_core.solid_element``, ``[grip] soft_tissue_pressure =
"crouzeix_raviart"``): the linear operator against the prototype's measurement, the static
stage's kernels against the linear assembly, the rigid end-face coupling with the face-centre
DOFs, the skin's contact areas, and the grip's tangent against the residual.
"""
from __future__ import annotations

import glob
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from skfem import ElementTetCCR, MeshTet

from fe_core import joints as jt
from fe_core.assembly import assemble, assemble_single, dof_components, dofs_on_node_set
from fe_core.element_local import local_response
from fe_core.hyperelastic import condensed_response, element_group
from fe_core.materials import MooneyRivlin, Rayleigh
from fe_core.mesh import MESH_PRESETS, cached_mesh
from fe_core.model import face_coupling
from fe_core.solid_element import element_of_size, scalar_basis, static_intorder
from fingervib.config import config_from_dict, load_config

SHIPPED = Path(__file__).resolve().parents[2] / "fingervib" / "preload_states" / "coarse"

# soft-tissue-like law (K/μ ~ 10³ so the tangent check is well conditioned)
MR = MooneyRivlin(C10_Pa=1.2e3, C01_Pa=3.0e2, C11_Pa=5.0e1, D1_per_Pa=1e-6, D2_per_Pa=1e-3,
                  density_kg_m3=1e3, prony=None, rayleigh=Rayleigh())


def _cube(n=2):
    return MeshTet.init_tensor(*(np.linspace(0.0, 0.01, n + 1),) * 3)


@pytest.fixture(scope="module")
def coarse(tmp_path_factory):
    cfg = load_config()
    return cfg, cached_mesh(cfg.geometry, MESH_PRESETS["coarse"], tmp_path_factory.mktemp("m"))


# ----------------------------------------------------------------------------- linear operator

def _distal_segment(fm):
    el = np.flatnonzero(np.asarray(fm.element_segment) == 0)
    tets = np.asarray(fm.tets)[el]
    used = np.unique(tets)
    inv = -np.ones(fm.n_nodes, int)
    inv[used] = np.arange(len(used))
    sm = MeshTet(np.ascontiguousarray(np.asarray(fm.points)[used].T),
                 np.ascontiguousarray(inv[tets].T))
    return (sm, np.asarray(fm.element_group)[el], inv[fm.node_sets["end_dip_distal"]],
            inv[fm.node_sets["dorsal_distal"]])


def test_linear_ccr_distal_segment_reproduces_the_prototype(coarse):
    """The prototype's measurement (fe_core.mixed_forms 'P2+-P1disc', bench/bench_mixed_forms.py:
    |u| at the dorsal point 0.3468 per m of y-drive of the DIP face at 1 kHz, coarse distal
    segment) by the other path: fe_core.assembly on 'ccr' with the condensed 'p1disc' volumetric
    term (its own element-wise projection, its own quadrature). 0.3468 is printed to 4 digits:
    ±0.0006 (P2–P0 gives 0.3377 and P2–P1disc 1.514, so this fails for either)."""
    from fe_core.solvers import factorize
    cfg, fm = coarse
    sm, eg, drive, dorsal = _distal_segment(fm)
    mats = cfg.materials.as_dict()
    used = {g: mats[g] for g in fm.group_names if g in mats}
    fe = assemble(sm, eg, fm.group_names, used, order="ccr", volumetric="p1disc")
    assert fe.n_dof == 3 * (sm.nvertices + sm.nedges + sm.nfacets + sm.nelements)
    w = 2 * np.pi * 1000.0
    Z = (fe.stiffness(w) + 1j * w * fe.C_rayleigh - w * w * fe.M).tocsc()
    bd = dofs_on_node_set(fe.basis, drive)           # the face's vertex, edge and face DOFs
    assert np.intersect1d(bd, fe.basis.facet_dofs.ravel()).size > 0
    ub = np.array([0.0, 1.0, 0.0])[dof_components(fe.basis)[bd]]
    fr = np.setdiff1d(np.arange(fe.n_dof), bd)
    x = factorize(Z[fr][:, fr].tocsc(), "auto").solve(-(Z[fr][:, bd] @ ub))
    u = np.zeros(fe.n_dof, complex)
    u[bd], u[fr] = ub, x
    amp = float(np.linalg.norm(u[fe.node_dofs(dorsal)[0]]))
    assert amp == pytest.approx(0.3468, abs=6e-4)


def test_static_ccr_tangent_at_rest_is_the_linear_ccr_stiffness():
    """At u = 0 the static stage's CCR soft-tissue group (u–p with the linear discontinuous
    pressure, degree-6 rule), its pressure condensed, is the linear CCR operator of
    fe_core.assembly (2μ dev + K Bᵀ M⁻¹ B, degree 6 / 4 rules): both quadratures are exact
    for these polynomials, so equal to round-off (1e-10 of max|K|)."""
    sm = _cube()
    fe = assemble_single(sm, MR, order="ccr", volumetric="p1disc")
    sb = scalar_basis(sm, "ccr", static_intorder("ccr"))
    g = element_group(sb, MR, formulation="mixed_up", pressure_order=1)
    r = condensed_response(g, np.zeros(3 * sb.N), split=True)
    K = r.tangent
    assert abs(K - fe.K_reference).max() <= 1e-10 * abs(fe.K_reference).max()


def test_ccr_group_tangent_is_the_derivative_of_its_force():
    """Uncondensed u–p element matrices on CCR at a finite deformation (stretch 5 %, shear,
    random bubbles, nonzero pressures) against a central difference of the force along a
    random direction: relative 1e-6."""
    sm = _cube()
    sb = scalar_basis(sm, "ccr", static_intorder("ccr"))
    g = element_group(sb, MR, formulation="mixed_up", pressure_order=1)
    rng = np.random.default_rng(1)
    X = np.asarray(sb.doflocs).T
    u = np.zeros(3 * sb.N + g.pressure_dofs.size)
    Fm = np.array([[0.05, 0.02, 0.0], [0.0, -0.03, 0.01], [0.01, 0.0, 0.02]])
    u[:3 * sb.N] = (X @ Fm.T).ravel() + 1e-5 * rng.standard_normal(3 * sb.N)
    u[3 * sb.N:] = 1e-4 * rng.standard_normal(g.pressure_dofs.size)
    r = local_response(g, u, True)
    E, m = r.dofs.shape
    rows = np.broadcast_to(r.dofs[:, :, None], (E, m, m)).ravel()
    cols = np.broadcast_to(r.dofs[:, None, :], (E, m, m)).ravel()
    K = sp.csr_matrix((r.K_local.ravel(), (rows, cols)), shape=(len(u), len(u)))
    v = 1e-8 * rng.standard_normal(len(u))
    fd = (local_response(g, u + v, False).force - local_response(g, u - v, False).force) / 2
    assert np.linalg.norm(fd - K @ v) <= 1e-6 * np.linalg.norm(K @ v)


# ----------------------------------------------------------------------------- coupling, skin

def test_ccr_face_coupling_moves_the_face_rigidly():
    """face_coupling on CCR slaves the face-centre DOFs too: a reference-point motion [u, θ]
    gives a field that is the rigid motion at every quadrature point of the face (the CCR
    basis is nodal, so every coupled node must carry the rigid value). Without the face DOFs
    the face bubble would be free (0 here) and the face would bulge by ~|θ| h."""
    from skfem import Basis, ElementVector
    sm = _cube(3)
    vb = Basis(sm, ElementVector(ElementTetCCR()), intorder=4)
    face_nodes = np.flatnonzero(np.isclose(sm.p[0], 0.0))
    ref = np.array([-0.01, 0.004, 0.006])
    c = face_coupling(vb, face_nodes, "x0", ref)
    on_face = vb.mesh.facets_satisfying(lambda x: np.isclose(x[0], 0.0))
    face_dofs = vb.facet_dofs[:, on_face].ravel()
    assert np.isin(face_dofs, c.dofs).all()
    T, free = jt.rigid_coupling_transform(vb.N, [c])
    g = np.array([1e-4, -2e-4, 3e-4, 0.02, -0.01, 0.03])
    u = T @ np.concatenate([np.zeros(free.size), g])
    from skfem import FacetBasis
    fbas = FacetBasis(sm, ElementVector(ElementTetCCR()), facets=on_face, intorder=4)
    x = np.asarray(fbas.global_coordinates())          # (3, F, Q)
    rigid = g[:3][:, None, None] + np.cross(g[3:], (x - ref[:, None, None]).T.reshape(-1, 3)
                                            ).reshape(x.shape[2], x.shape[1], 3).T
    val = np.asarray(fbas.interpolate(u))
    assert np.abs(val - rigid).max() <= 1e-12 * np.abs(rigid).max()


def test_ccr_skin_areas_are_the_seven_point_rule(coarse):
    """CCR skin: every skin facet's centroid node is a contact node with 9/20 of its area,
    each vertex 1/20, each midpoint 2/15 (sum: the skin's area)."""
    from fe_core.model import skfem_mesh
    from fe_core.preload import skin_p2
    _, fm = coarse
    sm = skfem_mesh(fm)
    sk = skin_p2(fm, scalar_basis(sm, "ccr", 0))
    f = np.asarray(fm.skin_facets)[:, :3]
    p = np.asarray(fm.points)
    A = 0.5 * np.linalg.norm(np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]), axis=1)
    assert sk.areas_m2.sum() == pytest.approx(A.sum(), rel=1e-12)
    nv, ne = sm.nvertices, sm.nedges
    centre = sk.facets[3 * len(f):4 * len(f), 2]             # (ab, bc, centroid)
    assert centre.min() >= nv + ne
    np.testing.assert_allclose(sk.areas_m2[centre], 9 * A / 20, rtol=1e-12)
    np.testing.assert_allclose(sk.points_m[centre], p[f].mean(axis=1), atol=1e-15)
    assert np.isin(centre, np.unique(sk.facets)).all()


# ----------------------------------------------------------------------------- grip problem

@pytest.fixture(scope="module")
def ccr_grip(coarse):
    from fingervib.stages import preload as st_preload
    cfg, fm = coarse
    ccfg = replace(cfg, grip=replace(cfg.grip, soft_tissue_pressure="crouzeix_raviart"))
    return ccfg, fm, st_preload.preload_setup(ccfg, fm)


def test_ccr_grip_tangent_is_the_derivative_of_the_residual(ccr_grip):
    """The full grip problem on CCR (contact on the CCR skin nodes, finite end-face rotations,
    fast fixed-pattern assembly, flexion control) at a deformed state: every free node moved
    0.3 mm toward the handle axis (the skin enters the covering; the end faces stay), the
    joints flexed by 0.002 rad, random displacements and pressures; central difference of the
    residual along a random direction of 1e-9 per unknown against the tangent: relative 1e-6
    (the P2 grip measured 2e-10, tests/fe_core/test_fast_assembly.py)."""
    from fe_core.preload import FlexionControl
    _, fm, setup = ccr_grip
    assert setup.params.element == "ccr" and setup.params.pressure_order == 1
    assert 3 * setup.basis.N == setup.n_fe
    prob = setup.problem
    ctl = FlexionControl(prob)
    rng = np.random.default_rng(5)
    q = np.zeros(setup.T.shape[1])
    Tf = setup.T[:setup.n_fe, :setup.n_free].tocoo()
    dof = np.empty(setup.n_free, dtype=np.int64)
    dof[Tf.col] = Tf.row
    X = np.asarray(setup.basis.doflocs).T[dof // 3]
    radial = np.zeros_like(X)
    radial[:, :2] = X[:, :2] / np.linalg.norm(X[:, :2], axis=1)[:, None]
    q[:setup.n_free] = -3e-4 * radial[np.arange(setup.n_free), dof % 3] \
        + 1e-6 * rng.standard_normal(setup.n_free)
    for j in ("dip", "pip", "mcp"):
        q[setup.layout[f"{j}_flex"].start] = 0.002
    q[setup.T.shape[1] - (setup.T.shape[0] - setup.n_fe):] = \
        1e-6 * rng.standard_normal(setup.T.shape[0] - setup.n_fe)
    z = np.concatenate([q, [0.01]])
    R, K = ctl.residual_and_tangent(z, 1.0)
    assert prob.last_contact_state.normal_force.max() > 0           # some nodes in contact
    v = 1e-9 * rng.standard_normal(len(z))
    fd = (ctl.residual(z + v, 1.0) - ctl.residual(z - v, 1.0)) / 2.0
    Kv = K @ v
    assert np.linalg.norm(fd - Kv) <= 1e-6 * np.linalg.norm(Kv)


def test_a_p2_state_is_never_a_ccr_state(ccr_grip):
    """Separate cache keys for the two formulations (a shipped P2–P0 file is never looked up
    for CCR), and a P2 state handed to a CCR setup is refused by name, not misread."""
    from fe_core.preload import PreloadState, equilibrium_check
    from fingervib.stages.preload_inputs import preload_inputs
    ccfg, fm, setup = ccr_grip
    assert preload_inputs(ccfg) != preload_inputs(config_from_dict({}))
    files = glob.glob(str(SHIPPED / "preload_15N_*.npz"))
    if not files:
        pytest.skip("no shipped coarse 15 N state")
    st = PreloadState.load(files[0])
    assert st.element == "p2"
    from fe_core.model import skfem_mesh
    assert element_of_size(skfem_mesh(fm), st.displacement_m.size) == "p2"
    with pytest.raises(ValueError, match="pressure order|elements"):
        equilibrium_check(setup, st)
