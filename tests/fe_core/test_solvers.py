"""Direct sparse solvers agree with each other and with a dense solve."""
import numpy as np
import pytest
import scipy.sparse as sp
from skfem import MeshTet

from fe_core import assembly as A
from fe_core import materials as mat
from fe_core import solvers as S

BACKENDS = ["superlu"] + (["pardiso", "pardiso-block"] if S.pardiso_available() else [])


@pytest.fixture(scope="module")
def fe_system():
    """Z = K + iωC − ω²M of a small free elastic block tied to ground by weak springs."""
    mesh = MeshTet.init_tensor(*[np.linspace(0, 0.01, 4)] * 3)
    fe = A.assemble_single(mesh, mat.LinearElastic(1e6, 0.3, 1000.0, mat.Rayleigh(10.0, 1e-4)),
                           order=2)
    w = 2 * np.pi * 400.0  # above the first resonances: an indefinite complex symmetric Z
    Ks = sp.diags(np.full(fe.n_dof, 1e-3 * fe.K_elastic.diagonal().mean()))
    Z = (fe.K_elastic + Ks + 1j * w * fe.C_rayleigh - w**2 * fe.M).tocsr()
    rng = np.random.default_rng(1)
    B = rng.standard_normal((fe.n_dof, 3)) + 1j * rng.standard_normal((fe.n_dof, 3))
    return Z, B, np.linalg.solve(Z.toarray(), B)


def rel(X, Y):
    return np.linalg.norm(X - Y) / np.linalg.norm(Y)


@pytest.mark.parametrize("backend", BACKENDS + ["auto"])
def test_backend_matches_dense(fe_system, backend):
    Z, B, X0 = fe_system
    f = S.factorize(Z, backend)
    assert f.backend == S.resolve_backend(backend)
    assert rel(f.solve(B), X0) < 1e-10
    assert rel(f.solve(B[:, 1]), X0[:, 1]) < 1e-10  # a single vector RHS too


@pytest.mark.skipif(not S.pardiso_available(), reason="MKL PARDISO not installed")
def test_pardiso_unsymmetric_and_analysis_reuse(fe_system):
    Z, B, X0 = fe_system
    f = S.factorize(Z, "pardiso")
    assert f.symmetric  # K + iωC − ω²M is complex symmetric → LDLᵀ (mtype 6)
    f2 = S.factorize(2.0 * Z, "pardiso", previous=f)
    assert f2.reused_analysis and rel(f2.solve(B), X0 / 2) < 1e-10
    with pytest.raises(RuntimeError):
        f.solve(B)  # consumed by the reuse
    n = Z.shape[0]
    Zu = (Z + sp.diags(np.full(n - 1, 0.1 * abs(Z.diagonal()).mean()), 1)).tocsr()
    fu = S.factorize(Zu, "pardiso")
    assert not fu.symmetric
    assert rel(fu.solve(B), np.linalg.solve(Zu.toarray(), B)) < 1e-10
    assert rel(S.solve(Zu, B, "superlu"), fu.solve(B)) < 1e-10


@pytest.mark.skipif(not S.pardiso_available(), reason="MKL PARDISO not installed")
@pytest.mark.parametrize("symmetric", [True, False])
def test_pardiso_real_arithmetic_equals_the_dense_solve(fe_system, symmetric):
    """The real matrix types (−2 / 11) of a real indefinite matrix (K − ω²M above its first
    resonances; a superdiagonal added for the unsymmetric case): real and complex right-hand
    sides against the dense solve to 1e-10, analysis reuse, and a complex matrix refused."""
    Z, B, _ = fe_system
    Kr = sp.csr_matrix(Z.real)
    if not symmetric:
        Kr = (Kr + sp.diags(np.full(Kr.shape[0] - 1, 0.1 * abs(Kr.diagonal()).mean()), 1)).tocsr()
    dense = Kr.toarray()
    f = S.factorize(Kr, "pardiso", symmetric=symmetric, real_arithmetic=True)
    assert f.real and f.symmetric == symmetric
    x = f.solve(B[:, 0].real)
    assert x.dtype == np.float64
    assert rel(x, np.linalg.solve(dense, B[:, 0].real)) < 1e-10
    assert rel(f.solve(B), np.linalg.solve(dense, B)) < 1e-10       # complex RHS: Re and Im
    f2 = S.factorize(3.0 * Kr, "pardiso", symmetric=symmetric, real_arithmetic=True, previous=f)
    assert f2.reused_analysis and rel(f2.solve(B), np.linalg.solve(dense, B) / 3) < 1e-10
    with pytest.raises(ValueError, match="real_arithmetic needs a real matrix"):
        S.factorize(Z, "pardiso", real_arithmetic=True)


def test_common_pattern_reconstructs_each_matrix():
    a = sp.random(30, 30, density=0.1, random_state=2, format="csr")
    b = sp.random(30, 30, density=0.1, random_state=3, format="csr") * 1j
    P, (da, db) = S.common_pattern([a, b])
    assert P.nnz == (abs(a) + abs(b)).nnz
    for M, d in ((a, da), (b, db)):
        R = sp.csr_matrix((d, P.indices, P.indptr), shape=P.shape)
        assert abs(R - M).max() == 0.0
    assert np.array_equal(S.on_pattern(a, P), da)
    with pytest.raises(ValueError):
        S.on_pattern(sp.eye(30) + a, sp.csr_matrix(a))  # diagonal not in a's pattern


@pytest.mark.skipif(not S.pardiso_available(), reason="MKL PARDISO not installed")
def test_mkl_found_near_the_prefix_is_pypardisos_library():
    """The direct look-up in the environment's lib (instead of pypardiso's recursive glob)
    loads the same mkl_rt file as pypardiso's own search."""
    import os
    from pypardiso.pardiso_wrapper import PyPardisoSolver
    near = S._mkl_rt_near_prefix()
    assert near is not None
    assert os.path.realpath(near._name) == os.path.realpath(PyPardisoSolver().libmkl._name)
