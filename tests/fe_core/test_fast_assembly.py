"""The fast Newton path of the static grip against the reference path it replaces.

``StaticProblem.fast_assembly`` (closed-form element tangents, fixed-pattern reduced assembly,
``fe_core.reduced_assembly``) must give the reference path's residual and tangent to round-off,
and the lazy tangent of ``newton_solve`` the reference iterates bit for bit. Checked at the
shipped coarse 15 N grip: contact with sliding nodes, finite end-face rotations, all eight
material groups (Mooney–Rivlin u–p soft tissue, SVK bone and nail, neo-Hookean HCT).
"""
from __future__ import annotations

import glob
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from fe_core.constitutive import (complex_step_tangent, det3, mr_iso_tangent,
                                  mr_iso_tangent_closed, mr_tangent, mr_tangent_closed,
                                  svk_stress, svk_tangent)
from fe_core.materials import LinearElastic, MooneyRivlin
from fe_core.mesh import MESH_PRESETS, cached_mesh
from fe_core.nonlinear import newton_solve
from fe_core.preload import PreloadState, make_linear_solver
from fe_core.preload.state import _at_state
from fingervib.config import load_config

SHIPPED = Path(__file__).resolve().parents[2] / "fingervib" / "preload_states" / "coarse"


def _random_F(n=200, seed=0):
    rng = np.random.default_rng(seed)
    F = np.eye(3) + 0.4 * rng.standard_normal((n, 4, 3, 3))
    return F[det3(F) > 0.05]


def test_closed_form_tangents_equal_the_complex_step():
    """Relative to max|A|: the complex step is exact to round-off (no truncation error at
    h = 1e-30), so both are the same derivative and differ by a few ulp of the largest
    entries; 1e-13 leaves 100× margin over the 1e-15 measured."""
    F = _random_F()
    mr = MooneyRivlin(C10_Pa=1.2e3, C01_Pa=3.0e2, C11_Pa=5.0e1, D1_per_Pa=1e-6,
                      D2_per_Pa=1e-3, density_kg_m3=1e3, prony=None, rayleigh=None)
    le = LinearElastic(E_Pa=1.75e10, nu=0.3, density_kg_m3=2e3, rayleigh=None)
    for ref, new in [(mr_iso_tangent(F, mr), mr_iso_tangent_closed(F, mr)),
                     (mr_tangent(F, mr), mr_tangent_closed(F, mr)),
                     (complex_step_tangent(lambda G: svk_stress(G, le), F), svk_tangent(F, le))]:
        assert np.abs(new - ref).max() <= 1e-13 * np.abs(ref).max()


@pytest.fixture(scope="module")
def grip(tmp_path_factory):
    from fingervib.stages import preload as st_preload
    cfg = load_config()
    mesh = cached_mesh(cfg.geometry, MESH_PRESETS["coarse"], tmp_path_factory.mktemp("mesh"))
    setup = st_preload.preload_setup(cfg, mesh)
    files = glob.glob(str(SHIPPED / "preload_15N_*.npz"))
    if not files:
        pytest.skip("no shipped coarse 15 N state")
    state = PreloadState.load(files[0])
    if state.mesh_hash and state.mesh_hash != mesh.content_hash():
        pytest.skip("this gmsh meshes the coarse finger differently from the shipped state")
    return setup, state


def _both(setup, state, z_shift=None):
    prob = setup.problem
    out = {}
    with _at_state(setup, state) as (ctl, z):
        if z_shift is not None:
            z = z + z_shift
        for fast in (False, True):
            prob.fast_assembly = fast
            try:
                R, K = ctl.residual_and_tangent(z, 1.0)
                out[fast] = (R, K, prob._scale, ctl.residual(z, 1.0))
            finally:
                prob.fast_assembly = True
    return out, z


def test_fast_residual_and_tangent_equal_the_reference(grip):
    """|ΔR| ≤ 1e-12 × the force scale (the generalised forces are sums of nodal forces of up to
    the force scale, 70 N here, summed in another order: measured 1e-16 N) and
    max|ΔK| ≤ 1e-13 × max|K| (measured 3e-16: round-off of the same sums)."""
    setup, state = grip
    out, _ = _both(setup, state)
    (Rr, Kr, sr, _), (Rf, Kf, sf, Rf0) = out[False], out[True]
    assert sf == sr
    assert np.array_equal(Rf, Rf0)                 # residual-only path: the same vector
    assert np.abs(Rf - Rr).max() <= 1e-12 * sr
    assert Kf.shape == Kr.shape
    assert abs(Kf - Kr).max() <= 1e-13 * abs(Kr).max()
    # the reference stores no entry the fast pattern lacks
    P = sp.csr_matrix((np.ones(Kf.nnz), Kf.indices, Kf.indptr), shape=Kf.shape)
    Pr = sp.csr_matrix((np.ones(Kr.nnz), Kr.indices, Kr.indptr), shape=Kr.shape)
    assert (Pr - Pr.multiply(P)).nnz == 0


def test_fast_tangent_is_the_derivative_of_the_residual(grip):
    """Central difference of the residual along a random direction of 1e-9 m per unknown
    (truncation O(h²) and round-off |R|·ε/h both far below): relative error ≤ 1e-6
    (measured 2e-10)."""
    setup, state = grip
    prob = setup.problem
    rng = np.random.default_rng(3)
    with _at_state(setup, state) as (ctl, z):
        _, K = ctl.residual_and_tangent(z, 1.0)
        v = 1e-9 * rng.standard_normal(len(z))
        fd = (ctl.residual(z + v, 1.0) - ctl.residual(z - v, 1.0)) / 2.0
    assert prob.fast_assembly
    Kv = K @ v
    assert np.linalg.norm(fd - Kv) <= 1e-6 * np.linalg.norm(Kv)


def test_fast_pattern_is_fixed_so_pardiso_reuses_its_analysis(grip):
    """Two states (the 15 N grip and a perturbed one): the same CSR pattern object, and the
    linear solver's second factorisation reuses the first one's symbolic analysis."""
    setup, state = grip
    rng = np.random.default_rng(5)
    out1, z1 = _both(setup, state)
    out2, z2 = _both(setup, state, 1e-7 * rng.standard_normal(len(out1[True][0])))
    K1, K2 = out1[True][1], out2[True][1]
    assert np.array_equal(K1.indptr, K2.indptr) and np.array_equal(K1.indices, K2.indices)
    solve = make_linear_solver("auto")
    if solve.backend != "pardiso":
        pytest.skip("PARDISO not available")
    solve(K1, -out1[True][0])
    solve(K2, -out2[True][0])
    assert solve.memo["fact"].reused_analysis


class _Counting:
    """A problem wrapper counting tangent assemblies."""

    def __init__(self, ctl):
        self.ctl, self.n_tangent = ctl, 0

    def residual(self, z, lf):
        return self.ctl.residual(z, lf)

    def residual_and_tangent(self, z, lf):
        self.n_tangent += 1
        return self.ctl.residual_and_tangent(z, lf)

    def tangent(self, z, lf):
        return self.residual_and_tangent(z, lf)[1]

    def force_scale(self, z, lf):
        return self.ctl.force_scale(z, lf)

    def correction_size(self, dz):
        return self.ctl.correction_size(dz)


def test_newton_assembles_one_tangent_per_correction(grip):
    """From the 15 N state with the mean flexion raised by 1e-4 rad (a real Newton solve of
    the ramp): one tangent per linear solve, none at the converged iterate, and the same
    solution with either assembly path (round-off apart)."""
    setup, state = grip
    opts = replace(setup.params.newton, max_iter=15, line_search_after=0)
    prob = setup.problem
    res = {}
    with _at_state(setup, state) as (ctl, z):
        z0 = z
        psi = state.mean_flexion_rad
        ctl.psi_path = (psi, psi + 1e-4)
        for fast in (False, True):
            prob.fast_assembly = fast
            try:
                p = _Counting(ctl)
                solver = make_linear_solver("auto")
                n_solve = [0]

                def counted(K, b):
                    n_solve[0] += 1
                    return solver(K, b)
                zc, rec = newton_solve(p, z0, 1.0, opts, counted)
                res[fast] = (zc, rec, p.n_tangent, n_solve[0])
            finally:
                prob.fast_assembly = True
    for fast in (False, True):
        zc, rec, n_tan, n_sol = res[fast]
        assert n_tan == n_sol == rec["iterations"]
    # the same iterates up to round-off: measured 1.6e-15 apart after 8 iterations (z in m and
    # N·m); 1e-10 would still flag any change of the Newton path itself
    assert np.abs(res[True][0] - res[False][0]).max() <= 1e-10


@pytest.mark.parametrize("formulation", ["mixed_up", "mean_dilatation", "displacement", "svk"])
def test_fast_path_on_a_tied_block(formulation):
    """A P2 block: base clamped (empty rows of T), the top face's y-DOFs tied to one unknown
    (a rigid platen: a column shared by many DOFs, reduced like a coupled row), each
    formulation the element groups know, at a deformed state. Residual to 1e-12 of the force
    scale and tangent to 1e-13 of max|K| of the reference (the same sums in another order)."""
    from skfem import Basis, ElementTetP2, MeshTet
    from fe_core.hyperelastic import element_group, n_unknowns
    from fe_core.static_problem import StaticProblem, constraint_map
    soft = MooneyRivlin(C10_Pa=1704.0, C01_Pa=100.0, C11_Pa=8160.0, D1_per_Pa=1e-9,
                        D2_per_Pa=1e-9, density_kg_m3=2000.0)
    h = 4e-3
    m = MeshTet.init_tensor(*(np.linspace(0, h, 3),) * 3)
    b = Basis(m, ElementTetP2(), intorder=2)
    if formulation == "svk":
        grp = element_group(b, LinearElastic(E_Pa=1e6, nu=0.3, density_kg_m3=1e3))
    else:
        grp = element_group(b, soft, formulation=formulation)
    n = n_unknowns(b, [grp])
    x = b.doflocs
    bot, top = np.where(np.isclose(x[1], 0))[0], np.where(np.isclose(x[1], h))[0]
    T, _ = constraint_map(n, (3 * bot[:, None] + np.arange(3)).ravel(), ties=[3 * top + 1])
    prob = StaticProblem([grp], T)
    rng = np.random.default_rng(11)
    q = 2e-5 * rng.standard_normal(T.shape[1])
    if grp.pressure_dofs is not None:          # pressures of a few hundred Pa, as p̂ = p/κ
        q[-len(grp.pressure_dofs):] = 300.0 / grp.pressure_scale
    out = {}
    for fast in (False, True):
        prob.fast_assembly = fast
        R, K = prob.residual_and_tangent(q, 1.0)
        out[fast] = (R, sp.csr_matrix(K), prob._scale)
    (Rr, Kr, sr), (Rf, Kf, _) = out[False], out[True]
    assert np.abs(Rf - Rr).max() <= 1e-12 * sr
    assert abs(Kf - Kr).max() <= 1e-13 * abs(Kr).max()
