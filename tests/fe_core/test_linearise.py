"""Linearisation about a static grip (fe_core.linearise) on a coarser-than-coarse mesh."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp

from fe_core.harmonic import solve_harmonic, transmissibility
from fe_core.linearise import linearise
from fe_core.mesh import MeshSpec, cached_mesh
from fe_core.model import build_linear_model
from fe_core.preload import PreloadParams, build_preload, solve_flexion, zero_state
from fe_core.solvers import is_symmetric
from fingervib.config import load_config

TEST_SPEC = MeshSpec(h_m=0.006, nail_h_m=0.004, core_circle_divisions=4)
MEAN_FLEXION_RAD = 0.03  # measured: 0.26 N of grip, 81 nodes in contact on this mesh


@pytest.fixture(scope="module")
def materials():
    return load_config().materials.as_dict()


@pytest.fixture(scope="module")
def mesh(tmp_path_factory):
    return cached_mesh(load_config().geometry, TEST_SPEC, tmp_path_factory.mktemp("mesh"))


@pytest.fixture(scope="module")
def setup(mesh, materials):
    return build_preload(mesh, materials)


def _rel(A, B):
    return sp.linalg.norm(A - B) / sp.linalg.norm(B)


@pytest.mark.parametrize("pressure_order, volumetric", [(0, "mean"), (1, "p1disc")])
def test_zero_preload_equals_linear_model(mesh, materials, setup, pressure_order, volumetric):
    """At zero preload with the mesh's contact set tied in both, every operator equals
    fe_core.model's of the same discretisation (P2 with the element pressure condensed:
    constant → 'mean', linear discontinuous → 'p1disc')."""
    state = dataclasses.replace(zero_state(setup), pressure_order=pressure_order)
    lin = linearise(state, mesh, materials, contact_nodes="tied")
    ref = build_linear_model(mesh, materials, order=2, volumetric=volumetric)
    assert lin.n_dof == ref.n_dof and lin.output_names == ref.output_names
    assert _rel(lin.K0, ref.K0) <= 1e-8
    assert _rel(lin.M, ref.M) <= 1e-8
    assert _rel(lin.C, ref.C) <= 1e-8
    assert len(lin.K_visco) == len(ref.K_visco) == 3
    w = 2 * np.pi * 150.0
    for (A, wa), (B, wb) in zip(lin.K_visco, ref.K_visco):
        assert _rel(A, B) <= 1e-8 and wa(w) == pytest.approx(wb(w), rel=1e-14)
    assert np.linalg.norm(lin.B_K - ref.B_K) <= 1e-8 * np.linalg.norm(ref.B_K)
    assert np.linalg.norm(lin.B_C - ref.B_C) <= 1e-8 * np.linalg.norm(ref.B_C)
    assert (lin.Cp != ref.Cp).nnz == 0


def test_zero_preload_equals_linear_model_on_crouzeix_raviart(mesh, materials):
    """The same identity on the 3-D Crouzeix–Raviart element (``PreloadParams(element='ccr',
    pressure_order=1)``): the linearisation's tangents (degree-6 rule, pressure condensed per
    element), its end-face coupling with the face-centre DOFs and its T equal
    fe_core.model's on ``order='ccr'``, ``volumetric='p1disc'``."""
    ccr = build_preload(mesh, materials, params=PreloadParams(element="ccr", pressure_order=1))
    state = zero_state(ccr)
    assert state.element == "ccr"
    lin = linearise(state, mesh, materials, contact_nodes="tied")
    ref = build_linear_model(mesh, materials, order="ccr", volumetric="p1disc")
    p2 = build_linear_model(mesh, materials, order=2, volumetric="mean")
    assert lin.n_dof == ref.n_dof > 2 * p2.n_dof
    assert _rel(lin.K0, ref.K0) <= 1e-8
    assert _rel(lin.M, ref.M) <= 1e-8
    assert _rel(lin.C, ref.C) <= 1e-8
    for (A, _), (B, _) in zip(lin.K_visco, ref.K_visco):
        assert _rel(A, B) <= 1e-8
    assert np.linalg.norm(lin.B_K - ref.B_K) <= 1e-8 * np.linalg.norm(ref.B_K)


def _negative_eigenvalues(A) -> int:
    """Inertia: number of negative eigenvalues of a real symmetric sparse matrix (PARDISO LDLᵀ,
    matrix type −2)."""
    import pypardiso
    s = pypardiso.PyPardisoSolver(mtype=-2)
    s.set_statistical_info_off()
    U = sp.triu(sp.csr_matrix(A), format="csr")
    U.sort_indices()
    s.factorize(U)
    neg = int(s.iparm[22])
    s.free_memory()
    return neg


@pytest.fixture(scope="module")
def grip_model(mesh, materials):
    # contact on every P2 skin node (PreloadParams.contact_nodes='p2'): its midpoints enter
    # the linearisation as springs too; the vertex-contact default is linearised by
    # tests/fingervib/test_system_preloaded.py on the shipped coarse 15 N state
    # strict Newton: the default's stagnation acceptance stalls this small mesh's P2 ramp at
    # ψ ≈ 0.02 (measured; strict: ψ 0.03 in ~170 s, 0.26 N, 61 midpoints pressing)
    strict = dataclasses.replace(PreloadParams().newton, stagnation_rtol=None)
    setup_p2 = build_preload(mesh, materials,
                             params=PreloadParams(contact_nodes="p2", newton=strict))
    st = solve_flexion(setup_p2, MEAN_FLEXION_RAD)
    return st, linearise(st, mesh, materials)


def test_preloaded_model_symmetric_stable_and_stiffer(grip_model, mesh, materials, setup):
    st, lin = grip_model
    assert st.n_in_contact >= 5
    # sticking contact springs, condensed tangents, reference Rayleigh: all symmetric
    for A in [lin.M, lin.C, lin.K0] + [K for K, _ in lin.K_visco]:
        assert is_symmetric(A, 1e-10)
    # stable: static stiffness positive definite, damping and mass positive semi-definite
    K_static = lin.K0 + sum((K * float(np.real(w(0.0))) for K, w in lin.K_visco),
                            sp.csr_matrix(lin.K0.shape))
    assert _negative_eigenvalues(K_static) == 0
    assert _negative_eigenvalues(lin.M + 1e-12 * sp.identity(lin.n_dof)) == 0
    assert _negative_eigenvalues(lin.C + 1e-9 * sp.identity(lin.n_dof)) == 0
    # the handle enters through the active contact springs and K_L only
    assert lin.meta["preload"]["n_in_contact"] == st.n_in_contact
    active = np.asarray(st.contact_node_ids)[np.asarray(st.contact_normal_force_N) > 0]
    assert np.any(active >= mesh.points.shape[0])        # P2 edge midpoints press too
    ref = linearise(zero_state(setup), mesh, materials, contact_nodes="tied")
    assert not np.allclose(lin.B_K, ref.B_K)


def test_preloaded_model_transmissibility_tends_to_one(grip_model):
    """Near the rigid-body limit at low frequency the finger follows the handle (T ≈ 1); the
    harmonic solve runs unchanged on the linearised model."""
    _, lin = grip_model
    f = np.array([0.5, 100.0])
    fr = solve_harmonic(lin, f, progress=False)
    T = transmissibility(fr.point("distal"), np.ones(3))
    assert np.all(np.isfinite(T)) and np.all(T > 0)
    # the palm is also grounded (K_ground ≪ K_L), so the DC limit is near but not exactly 1
    assert 0.8 < T[0] < 1.2


def test_bonded_layer_covering_is_wired_like_the_springs(grip_model, mesh, materials):
    """``covering='bonded_layer'``: the layer's (3k, 3k) stiffness enters K0, B_K and the
    contact-force rows consistently (a rigid translation with the handle stretches nothing),
    the model stays symmetric and stable, and a normal push of the contact nodes gives the
    force of ``bonded_layer_stiffness`` computed here on its own — larger than the Winkler
    springs' Σ k_n δ, since the bonded nearly incompressible layer cannot thin locally."""
    from fe_core.covering_layer import bonded_layer_stiffness
    from fe_core.model import contact_force
    from tests.fe_core.test_model import rigid_translation_q
    st, lin_w = grip_model
    lin = linearise(st, mesh, materials, covering="bonded_layer")
    u = np.array([1e-4, -2e-4, 3e-4])
    for m in (lin_w, lin):
        F = contact_force(m, rigid_translation_q(m, u), u)
        scale = np.abs(m.meta["contact"]["k_n"]).sum() * np.abs(u).max()
        assert np.abs(F).max() <= 1e-9 * scale           # round-off of N/m × m sums
    # ... and in the equations of motion at any ω: the contact terms of Z(ω) q and of the
    # right-hand side (B_K + iω B_C) u_h cancel, so both models leave the same residual
    # (inertia, palm/ground links); a handle input with the wrong damping column would not
    w = 2 * np.pi * 150.0
    res = [m.dynamic_matrix(w) @ rigid_translation_q(m, u) - m.rhs(w) @ u for m in (lin_w, lin)]
    force = np.abs(lin.rhs(w) @ u).max()
    assert np.abs(res[1] - res[0]).max() <= 1e-9 * force
    for A in (lin.K0, lin.C):
        assert is_symmetric(A, 1e-10)
    K_static = lin.K0 + sum((K * float(np.real(w(0.0))) for K, w in lin.K_visco),
                            sp.csr_matrix(lin.K0.shape))
    assert _negative_eigenvalues(K_static) == 0
    c = lin.meta["contact"]
    assert c["covering"] == "bonded_layer"
    pos = np.full(lin.meta["n_fe"], -1)
    pos[lin.meta["free_dofs"]] = np.arange(lin.meta["free_dofs"].size)
    dofs = pos[3 * np.asarray(c["node_ids"])[:, None] + np.arange(3)]
    assert np.all(dofs >= 0)
    delta = 5e-6
    q = np.zeros(lin.n_dof)
    q[dofs.ravel()] = (-delta * c["normals"]).ravel()
    grip = contact_force(lin, q, np.zeros(3))[0]
    cov = materials["covering"]
    K_L = bonded_layer_stiffness(c["points_m"], c["areas"], mesh.handle_radius_m,
                                 mesh.covering_thickness_m, 2 * (cov.C10_Pa + cov.C01_Pa),
                                 2 / cov.D1_per_Pa)
    n = np.asarray(c["normals"]).ravel()
    # the curvature blocks are ⟂ n, so n·K·n is the layer's alone (same inputs: to round-off)
    assert grip == pytest.approx(delta * n @ K_L @ n, rel=1e-9)
    assert grip > 1.5 * delta * lin_w.meta["contact"]["k_n"].sum()
