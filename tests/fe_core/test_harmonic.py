"""Harmonic sweeps through fe_core's API against closed-form base-excitation results."""
import numpy as np
import pytest
import scipy.sparse as sp
from skfem import MeshTet

from fe_core import assembly as A
from fe_core import materials as mat
from fe_core import solvers as S
from fe_core.harmonic import (paper_excitation, resonance_and_peak, solve_harmonic,
                              transmissibility)
from fe_core.linear_model import SecondOrderModel

SIZE = 0.01  # m, cube edge
SOFT = mat.MooneyRivlin(C10_Pa=2e3, C01_Pa=0.0, C11_Pa=0.0, D1_per_Pa=1e-6, D2_per_Pa=1e-6,
                        density_kg_m3=1000.0,
                        prony=mat.Prony((0.25, 0.13, 0.2), (0.01, 0.4, 2.0)),
                        rayleigh=mat.Rayleigh(0.0, 1e-3))  # β only: no damping of rigid motion


def sprung_block(k_total, c_total, where="mass", order=1):
    """Soft viscoelastic cube tied to a moving base by springs/dashpots in x, y and z.

    ``where='mass'``: per-DOF spring k_i = k m_i / m (m_i the row sums of M), so a rigid
    translation is an exact solution and the block is an SDOF system for any elasticity.
    ``where='bottom'``: equal springs on the z = 0 face nodes only.
    Returns the model, the block mass (kg) and the output node's DOFs.
    """
    mesh = MeshTet.init_tensor(*[np.linspace(0, SIZE, 4)] * 3)
    fe = A.assemble_single(mesh, SOFT, order=order)
    comp = A.dof_components(fe.basis)
    if where == "mass":
        share = np.asarray(fe.M.sum(axis=1)).ravel()
        share /= share[comp == 0].sum()
    else:
        bottom = np.nonzero(np.isclose(mesh.p[2], 0.0))[0]
        share = np.zeros(fe.n_dof)
        share[fe.node_dofs(bottom).ravel()] = 1.0 / bottom.size
    Ks, Cs = sp.diags(k_total * share), sp.diags(c_total * share)
    B = np.stack([(comp == c) * share for c in range(3)], axis=1)
    top = np.nonzero(np.all(np.isclose(mesh.p, [[SIZE], [SIZE], [SIZE]]), axis=0))[0]
    out = fe.node_dofs(top)[0]
    Cp = sp.csr_matrix((np.ones(3), (np.arange(3), out)), shape=(3, fe.n_dof))
    model = SecondOrderModel(M=fe.M, C=fe.C_rayleigh + Cs, K0=fe.K_elastic + fe.K_vol + Ks,
                             K_visco=fe.viscoelastic_terms(), B_K=k_total * B, B_C=c_total * B,
                             Cp=Cp, output_names=("top_x", "top_y", "top_z"))
    return model, RHO_V(), out


def RHO_V():
    return SOFT.density_kg_m3 * SIZE**3


def sdof_base_transmissibility(w, m, k, c):
    """Complex x/x_base of a mass on a spring k and dashpot c to a moving base."""
    return (k + 1j * w * c) / (k - m * w**2 + 1j * w * c)


@pytest.mark.parametrize("backend", ["superlu"] + (["pardiso"] if S.pardiso_available() else []))
def test_mass_proportional_springs_give_exact_sdof(backend):
    m = RHO_V()
    k, c = m * (2 * np.pi * 40.0) ** 2, 2 * 0.1 * m * 2 * np.pi * 40.0  # 40 Hz, ζ = 0.1
    model, _, _ = sprung_block(k, c)
    f = np.array([0.0, 5.0, 38.0, 40.0, 120.0, 600.0])
    fr = solve_harmonic(model, f, backend=backend, progress=False, field_freqs_Hz=[40.0])
    assert fr.backend == backend and fr.Y.shape == (6, 3, 3)
    ref = sdof_base_transmissibility(2 * np.pi * f, m, k, c)
    # rigid translation is exact: the soft, viscoelastic interior must not change it
    assert np.allclose(fr.Y, ref[:, None, None] * np.eye(3), rtol=1e-8, atol=1e-8)
    T = transmissibility(fr.point("top")[1:], paper_excitation(f[1:]))
    assert np.allclose(T, np.abs(ref[1:]), rtol=1e-8)
    # the stored field satisfies the model's own Z(ω) U = F (independent of the sweep's pattern)
    w = 2 * np.pi * 40.0
    R = model.dynamic_matrix(w) @ fr.fields[0] - model.rhs(w)
    assert np.linalg.norm(R) < 1e-10 * np.linalg.norm(model.rhs(w))


def test_transmissibility_tends_to_one_at_low_frequency_and_backends_agree():
    model, m, _ = sprung_block(k_total=50.0, c_total=0.05, where="bottom", order=2)
    f = np.array([0.0, 0.01, 1.0, 30.0, 300.0])
    fr = solve_harmonic(model, f, backend="superlu", progress=False)
    T = transmissibility(fr.point("top"), np.ones(3))
    assert T[0] == pytest.approx(1.0, abs=1e-9)  # static: the body follows the base rigidly
    assert T[1] == pytest.approx(1.0, abs=1e-4)  # 0.01 Hz ≪ 30 Hz first mode
    assert abs(T[2] - 1.0) > 1e-6  # but the response does depend on frequency
    if S.pardiso_available():
        fp = solve_harmonic(model, f, backend="pardiso", progress=False)
        assert np.allclose(fp.Y, fr.Y, rtol=1e-10, atol=1e-10 * np.abs(fr.Y).max())


def test_transmissibility_definition_vector_sum():
    nf = 4
    # finger moves like the handle: T = 1
    assert np.allclose(transmissibility(np.tile(np.eye(3), (nf, 1, 1)), paper_excitation(
        np.arange(1, nf + 1) * 10.0)), 1.0, rtol=1e-14)
    # every handle direction drives only finger x: |(3u0, 0, 0)| / (√3 u0) = √3
    H = np.zeros((nf, 3, 3), complex)
    H[:, 0, :] = 1.0
    assert np.allclose(transmissibility(H, (1, 1, 1)), np.sqrt(3), rtol=1e-14)
    # a 90° phase between finger components: magnitude √(|ux|² + |uy|²)
    H = np.zeros((1, 3, 3), complex)
    H[0, 0, 0], H[0, 1, 0] = 1.0, 1j
    assert transmissibility(H, (1, 0, 0))[0] == pytest.approx(np.sqrt(2), rel=1e-14)
    e = paper_excitation([100.0])
    assert np.abs(e[0]) == pytest.approx(np.full(3, 0.01 / (2 * np.pi * 100)), rel=1e-14)


def test_resonance_and_peak_parabolic_on_log_grid():
    m, fn, zeta = 0.01, 134.0, 0.15
    k, c = m * (2 * np.pi * fn) ** 2, 2 * zeta * m * 2 * np.pi * fn
    fine = np.geomspace(50, 400, 200001)
    Tf = np.abs(sdof_base_transmissibility(2 * np.pi * fine, m, k, c))
    f_true, T_true = fine[np.argmax(Tf)], Tf.max()
    grid = np.geomspace(10, 5000, 120)  # ~5 % spacing
    f_res, T_pk = resonance_and_peak(grid, np.abs(sdof_base_transmissibility(2 * np.pi * grid,
                                                                             m, k, c)))
    # a parabola through 3 samples 5 % apart: within 0.5 % (measured 0.27 % in f, 0.2 % in T)
    assert f_res == pytest.approx(f_true, rel=5e-3) and T_pk == pytest.approx(T_true, rel=5e-3)
    # and better than the best sample (which is up to 2.6 % off in f)
    T_grid = np.abs(sdof_base_transmissibility(2 * np.pi * grid, m, k, c))
    i = np.argmax(T_grid)
    assert abs(f_res - f_true) < abs(grid[i] - f_true) and abs(T_pk - T_true) < abs(T_grid[i] - T_true)
    assert resonance_and_peak([1.0, 2.0, 3.0], [3.0, 2.0, 1.0]) == (1.0, 3.0)  # edge: sample


@pytest.mark.parametrize("backend", ["superlu"] + (["pardiso"] if S.pardiso_available() else []))
def test_parallel_sweep_equals_sequential(backend):
    """workers=2 (spawned processes, one MKL thread each) gives the sequential sweep's
    responses and fields. SuperLU: the same computation, to round-off. PARDISO: its
    scaling/matching analysis depends on the values of the first matrix each process
    factorises, so pivots may differ (measured 1e-9 relative): rtol 1e-7."""
    model, _, _ = sprung_block(k_total=50.0, c_total=0.05, where="bottom", order=2)
    f = np.geomspace(10.0, 3000.0, 11)
    one = solve_harmonic(model, f, backend=backend, progress=False, field_freqs_Hz=[f[7]])
    two = solve_harmonic(model, f, backend=backend, progress=False, field_freqs_Hz=[f[7]],
                         workers=2)
    assert two.backend == one.backend
    rtol = 1e-12 if backend == "superlu" else 1e-7
    np.testing.assert_allclose(two.Y, one.Y, rtol=rtol, atol=rtol * 1e-2 * np.abs(one.Y).max())
    np.testing.assert_allclose(two.fields, one.fields, rtol=rtol,
                               atol=rtol * 1e-2 * np.abs(one.fields).max())
    assert np.all(two.factor_time_s > 0)
    with pytest.raises(ValueError, match="workers"):
        solve_harmonic(model, f, workers=0)
