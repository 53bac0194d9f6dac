"""The reduced-basis frequency solver (fe_core.reduced_basis) against closed forms, direct
sweeps and its own error estimate."""
import numpy as np
import pytest
import scipy.sparse as sp

from fe_core import materials as mat
from fe_core.harmonic import solve_harmonic
from fe_core.linear_model import SecondOrderModel
from fe_core.reduced_basis import (ReducedBasisSweep, solve_harmonic_reduced,
                                   transmissibility_of)

PRONY = mat.Prony((0.25, 0.13, 0.2), (0.01, 0.4, 2.0))   # Table 1's series
TISSUE = mat.MooneyRivlin(C10_Pa=2e3, C01_Pa=0.0, C11_Pa=0.0, D1_per_Pa=1e-6, D2_per_Pa=1e-6,
                          density_kg_m3=1000.0, prony=PRONY)
G_LONG_TERM_PA = 2 * TISSUE.C10_Pa        # μ = 2 (C10 + C01), the relaxed shear modulus


def shear_weight(w):
    """G*(ω) / G_∞ of the tissue (long-term moduli: ABAQUS semantics, fe_core.materials)."""
    return mat.deviatoric_weight(TISSUE, w)


# ----------------------------------------------------------------------------------------------
# 2 DOF: base — (k1, c1) — m1 — (Prony-weighted k2) — m2


M1, M2, K1, C1, K2 = 0.02, 0.01, 4e3, 1.5, 1.2e3


def two_dof_model():
    M = sp.diags([M1, M2])
    C = sp.csr_matrix(([C1], ([0], [0])), shape=(2, 2))
    K0 = sp.csr_matrix(([K1], ([0], [0])), shape=(2, 2))
    Kv = sp.csr_matrix(np.array([[K2, -K2], [-K2, K2]]))
    return SecondOrderModel(M=M, C=C, K0=K0, K_visco=((Kv, shear_weight),),
                            B_K=np.array([[K1], [0.0]]), B_C=np.array([[C1], [0.0]]),
                            Cp=sp.eye(2, format="csr"), input_names=("base",),
                            output_names=("m1", "m2"))


def two_dof_closed_form(f_Hz):
    """(u1, u2) per unit base displacement by Cramer's rule on the 2 × 2 dynamic matrix."""
    w = 2 * np.pi * np.asarray(f_Hz, float)
    k2 = K2 * shear_weight(w)
    z11 = K1 + k2 + 1j * w * C1 - w**2 * M1
    z22 = k2 - w**2 * M2
    det = z11 * z22 - k2**2
    b1 = K1 + 1j * w * C1
    return np.stack([b1 * z22 / det, b1 * k2 / det], axis=1)


def test_two_dof_exact_once_the_basis_spans_it():
    f = np.geomspace(5.0, 500.0, 60)
    rb = ReducedBasisSweep(two_dof_model(), 5.0, 500.0, tol=1e-12, real_basis=False,
                           n_moments=1, backend="superlu")
    rb.add_expansion_point(40.0)
    assert rb.V.shape[1] == 1                      # one complex vector: not the whole space yet
    ref = two_dof_closed_form(f)
    err1 = np.abs(rb.solve(f)[:, :, 0] - ref).max() / np.abs(ref).max()
    est1 = rb.estimate(f).max()
    assert err1 > 1e-3 and est1 > 1e-3             # a one-vector basis is visibly wrong ...
    rb.add_expansion_point(200.0)
    assert rb.V.shape[1] == 2                      # ... two vectors span C²
    Y = rb.solve(f)[:, :, 0]
    # the Galerkin solution in the whole space is the exact solution: round-off only
    np.testing.assert_allclose(Y, ref, rtol=1e-11, atol=1e-12 * np.abs(ref).max())
    assert rb.estimate(f).max() < 1e-11
    assert rb.residual(f).max() < 1e-11


def test_two_dof_real_basis_spans_with_one_point():
    """Real and imaginary parts of one complex response span R² (a real basis doubles the
    columns per solve)."""
    f = np.geomspace(5.0, 500.0, 30)
    rb = ReducedBasisSweep(two_dof_model(), 5.0, 500.0, tol=1e-12, n_moments=1,
                           real_basis=True, backend="superlu")
    rb.add_expansion_point(40.0)
    assert rb.V.shape[1] == 2 and rb.V.dtype == float
    np.testing.assert_allclose(rb.solve(f)[:, :, 0], two_dof_closed_form(f), rtol=1e-11)
    assert rb.estimate(f).max() < 1e-11


# ----------------------------------------------------------------------------------------------
# Base-excited viscoelastic shear layer: T = 1 / cos(k h), k = ω √(ρ / G*(ω))


LAYER_H_M, LAYER_RHO = 0.01, 1000.0


def shear_layer_model(n_el: int):
    """Linear FE chain of a shear layer (unit area) on a moving base, in the base's frame:
    w = u − u_base solves [G*(ω) K − ω² M] w = ω² M 1 u_base, i.e. B_M = −M·1. The stiffness
    is entirely Prony-weighted: G*(ω) = G_∞ · shear_weight(ω). Output: the top's relative
    displacement."""
    le = LAYER_H_M / n_el
    n = n_el + 1
    ke = G_LONG_TERM_PA / le * np.array([[1.0, -1.0], [-1.0, 1.0]])
    me = LAYER_RHO * le / 6 * np.array([[2.0, 1.0], [1.0, 2.0]])
    rows, cols, kv, mv = [], [], [], []
    for e in range(n_el):
        for a in range(2):
            for b in range(2):
                rows.append(e + a), cols.append(e + b)
                kv.append(ke[a, b]), mv.append(me[a, b])
    K = sp.csr_matrix((kv, (rows, cols)), shape=(n, n))[1:, 1:]   # base node fixed (w = 0)
    Mfull = sp.csr_matrix((mv, (rows, cols)), shape=(n, n))
    M = Mfull[1:, 1:]
    BM = -np.asarray(Mfull[1:, :].sum(axis=1))                      # −M·1 over all nodes
    zero = sp.csr_matrix((n - 1, n - 1))
    Cp = sp.csr_matrix(([1.0], ([0], [n - 2])), shape=(1, n - 1))
    return SecondOrderModel(M=M, C=zero, K0=zero, K_visco=((K, shear_weight),),
                            B_K=np.zeros((n - 1, 1)), B_C=np.zeros((n - 1, 1)), B_M=BM, Cp=Cp,
                            input_names=("base",), output_names=("top",))


def shear_layer_closed_form(f_Hz):
    w = 2 * np.pi * np.asarray(f_Hz, float)
    k = w * np.sqrt(LAYER_RHO / (G_LONG_TERM_PA * shear_weight(w)))
    return 1.0 / np.cos(k * LAYER_H_M) - 1.0     # relative top displacement per base unit


def test_viscoelastic_shear_layer_direct_and_reduced_match_closed_form():
    f = np.geomspace(10.0, 400.0, 150)             # three resonances of the layer
    model = shear_layer_model(n_el=1000)
    ref = shear_layer_closed_form(f)
    peak = np.abs(ref + 1).max()
    direct = solve_harmonic(model, f, backend="superlu", progress=False).Y[:, 0, 0]
    # linear elements: the error falls as 1/n_el² (measured 1.1e-3, 1.0e-4, 2.5e-5 of the peak
    # T ≈ 24 for 300, 1000, 2000 elements), largest at the lightly damped first resonance
    assert np.abs(direct - ref).max() / peak < 2e-4
    # the answer depends on the Prony series: the relaxed modulus alone is far off
    k_relaxed = 2 * np.pi * f * np.sqrt(LAYER_RHO / G_LONG_TERM_PA)
    assert np.abs(1 / np.cos(k_relaxed * LAYER_H_M) - 1 - ref).max() / peak > 0.5
    fr = solve_harmonic_reduced(model, f, tol=1e-7, backend="superlu")
    assert fr.Y.shape == (f.size, 1, 1) and fr.output_names == ("top",)
    assert fr.meta["max_estimate"] < 1e-7 and fr.meta["n_factorisations"] < 15
    # reduced vs direct: round-off of the solves near the resonance (measured 1.1e-9 of the
    # peak), far below the requested 1e-7
    assert np.abs(fr.Y[:, 0, 0] - direct).max() / peak < 1e-8
    assert np.abs(fr.Y[:, 0, 0] - ref).max() / peak < 2e-4


# ----------------------------------------------------------------------------------------------
# The greedy


def test_greedy_adds_the_trial_frequency_of_the_largest_estimate():
    model = shear_layer_model(n_el=120)
    # one moment per point: several steps before the 1e-9 tolerance
    rb = ReducedBasisSweep(model, 10.0, 2000.0, tol=1e-9, n_trial=200, n_initial=1,
                           n_moments=1, backend="superlu")
    rb.start()
    for _ in range(4):
        ind = rb.estimate(rb.trial_Hz)
        k = int(np.argmax(ind))
        assert ind[k] > rb.tol
        f_new = rb.greedy_step()
        assert f_new == rb.trial_Hz[k]             # the largest estimate, nowhere else
        assert rb.expansion_Hz[-1] == f_new and rb.trace[-1].estimate_before == ind[k]
        # and there the estimate collapses (the response is in the span)
        assert rb.estimate([f_new])[0] < 1e-6 * ind[k]


def test_reduced_terms_equal_the_projections_of_the_whole_basis():
    """The per-point extension of the reduced terms (only the new vectors' images, using
    A = Aᵀ real) equals V^H A_i V, Wᵀ A_i V, V^H B_k, Wᵀ B_k, C_k V and W^H C_kᵀ formed from
    the final bases in one go (reference computed here, independently)."""
    model = shear_layer_model(n_el=60)
    rb = ReducedBasisSweep(model, 10.0, 2000.0, tol=1e-9, n_moments=3, backend="superlu")
    for f in (30.0, 400.0, 1500.0):
        rb.add_expansion_point(f)
    V, W = rb.V, rb.W
    assert V.shape[1] > 3 and W.shape[1] > 1
    for t, (A, _) in enumerate(rb.ops):
        A = A.toarray()
        scale = np.abs(A).max()
        np.testing.assert_allclose(rb.Ar[t], V.conj().T @ A @ V, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(rb.Aw[t], W.conj().T @ A @ W, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(rb.Xwv[t], W.T @ A @ V, rtol=0, atol=1e-12 * scale)
    for k, (B, _) in enumerate(rb.loads):
        np.testing.assert_allclose(rb.Br[k], V.conj().T @ B, rtol=0, atol=1e-12 * np.abs(B).max())
        np.testing.assert_allclose(rb.Bw[k], W.T @ B, rtol=0, atol=1e-12 * np.abs(B).max())
    for k, (C, _) in enumerate(rb.out_terms):
        C = C.toarray()
        np.testing.assert_allclose(rb.Cr[k], C @ V, rtol=0, atol=1e-12)
        np.testing.assert_allclose(rb.Cw[k], W.conj().T @ C.T, rtol=0, atol=1e-12)


def test_a_coarser_greedy_grid_still_certifies_the_full_trial_grid():
    """With ``n_greedy_trial`` the steps evaluate every k-th trial point, but convergence is
    decided on the full grid: the final estimate there is below tol (evaluated here again),
    and the basis agrees with direct solves off the trial grid within the tolerance's order
    (factor 3 for frequencies between trial points)."""
    model = shear_layer_model(n_el=120)
    tol = 1e-6
    rb = ReducedBasisSweep(model, 10.0, 2000.0, tol=tol, n_trial=200, n_initial=1,
                           n_moments=1, n_greedy_trial=20, backend="superlu")
    assert rb.greedy_grid().size <= 21
    rb.reduce()
    assert rb.converged and rb._full_grid
    assert rb.estimate(rb.trial_Hz).max() <= tol
    assert rb.max_trial_estimate == pytest.approx(rb.estimate(rb.trial_Hz).max())
    f = np.geomspace(10.0, 2000.0, 37)[1:-1] * 1.007
    direct = solve_harmonic(model, f, progress=False, backend="superlu")
    T = transmissibility_of(rb.solve(f), rb.groups, rb.excitation)
    T_d = transmissibility_of(direct.Y, rb.groups, rb.excitation)
    assert (np.abs(T - T_d) / T_d.max(axis=0)).max() <= 3 * tol


# ----------------------------------------------------------------------------------------------
# The coarse finger (preloaded from the shipped 30 N state)


@pytest.fixture(scope="module")
def coarse_finger_30N(tmp_path_factory):
    import os
    from pathlib import Path

    from fingervib.cache import StageCache
    from fingervib.config import load_config
    from fingervib.stages.mesh import mesh_stage
    from fingervib.stages.sweep import model_factory_for
    cache_dir = Path(os.environ.get("FINGERVIB_CACHE") or tmp_path_factory.mktemp("cache"))
    cfg = load_config(None)
    mesh = mesh_stage(cfg, "coarse", cache_dir)
    return model_factory_for(cfg, mesh, "coarse", 30.0, StageCache(cache_dir))()


@pytest.mark.slow
def test_estimate_tracks_the_true_error_on_the_coarse_finger(coarse_finger_30N):
    """A loose basis (tol 1 %) so that the errors are well above round-off; direct solves at
    trial-grid frequencies away from the expansion points are the truth."""
    model = coarse_finger_30N
    rb = ReducedBasisSweep(model, 10.0, 5000.0, tol=1e-2).reduce()
    f = np.geomspace(10.0, 5000.0, 25)[1:-1] * 1.013     # off the expansion points
    direct = solve_harmonic(model, f, progress=False).Y
    T, dT_est, _ = rb.transmissibility_estimate(f)
    dT_true = transmissibility_of(direct - rb.solve(f), rb.groups, rb.excitation)
    peak = transmissibility_of(direct, rb.groups, rb.excitation).max(0)
    sig = dT_true > 1e-2 * (dT_true / peak).max() * peak  # where the error matters
    ratio = dT_est[sig] / dT_true[sig]
    print(f"estimate/true {ratio.min():.2f}–{ratio.max():.2f} at {sig.sum()} points, "
          f"{rb.n_factorisations} factorisations")
    assert sig.sum() >= 10
    assert ratio.min() > 1 / 3 and ratio.max() < 3, (ratio.min(), ratio.max())
