"""Assembly: patch test, symmetry/definiteness, vol+dev split, mass, Rayleigh, cantilever."""
import numpy as np
import pytest
import scipy.sparse.linalg as spla
from skfem import Basis, MeshTet, asm, condense, solve
from skfem.models.elasticity import linear_elasticity

from fe_core import assembly as A
from fe_core import materials as mat
from fe_core.solvers import factorize

E, NU, RHO = 1e6, 0.3, 1000.0
LE = mat.LinearElastic(E, NU, RHO, mat.Rayleigh(200.0, 1e-6))
_K, _MU = mat.bulk_shear_from_E_nu(E, NU)
# the same small-strain material written as Mooney–Rivlin (μ = 2 C10, K = 2 / D1), viscoelastic
MR_SAME = mat.MooneyRivlin(C10_Pa=_MU / 2, C01_Pa=0.0, C11_Pa=500.0, D1_per_Pa=2 / _K,
                           D2_per_Pa=1e-3, density_kg_m3=1500.0,
                           prony=mat.Prony((0.25, 0.13, 0.2), (0.01, 0.4, 2.0)),
                           rayleigh=mat.Rayleigh(0.0, 0.012))


def two_group_cube(n=4, size=0.01, distort=0.2, seed=0):
    """Cube of n³ hexes (6 tets each), interior nodes randomly moved, two groups by x."""
    mesh = MeshTet.init_tensor(*[np.linspace(0, size, n + 1)] * 3)
    p = mesh.p.copy()
    interior = np.ones(p.shape[1], bool)
    interior[mesh.boundary_nodes()] = False
    rng = np.random.default_rng(seed)
    p[:, interior] += distort * size / n * rng.uniform(-1, 1, (3, interior.sum()))
    mesh = MeshTet(p, mesh.t)
    group = (mesh.p[0, mesh.t].mean(axis=0) > size / 2).astype(int)
    return mesh, group


@pytest.mark.parametrize("order,volumetric", [(1, "full"), (2, "full"), (2, "mean")])
def test_patch_test_linear_field(order, volumetric):
    """A linear displacement prescribed on the boundary is reproduced inside to round-off."""
    mesh, group = two_group_cube()
    fe = A.assemble(mesh, group, ("le", "mr"), {"le": LE, "mr": MR_SAME}, order=order,
                    volumetric=volumetric)
    G = np.array([[1.0, 0.3, -0.2], [0.1, -0.5, 0.4], [0.25, 0.2, 0.7]]) * 1e-3
    c = np.array([1e-5, -2e-5, 3e-5])
    x = fe.basis.doflocs  # (3, n_dof): location of each DOF
    comp = A.dof_components(fe.basis)
    u_exact = np.einsum("ij,jk->ik", G, x)[comp, np.arange(fe.n_dof)] + c[comp]
    D = fe.basis.get_dofs().all()  # every DOF on the boundary facets (incl. P2 edge DOFs)
    u = solve(*condense(fe.K_reference, np.zeros(fe.n_dof), x=u_exact.copy(), D=D))
    assert np.abs(u - u_exact).max() < 1e-10 * np.abs(u_exact).max()


@pytest.mark.parametrize("order", [1, 2])
def test_symmetry_definiteness_mass_and_rigid_modes(order):
    mesh, group = two_group_cube(n=2 if order == 2 else 3)
    fe = A.assemble(mesh, group, ("le", "mr"), {"le": LE, "mr": MR_SAME}, order=order)
    K = fe.K_reference
    for Mx in (fe.M, K, fe.C_rayleigh, fe.K_vol, *fe.K_dev.values()):
        assert abs(Mx - Mx.T).max() <= 1e-14 * abs(Mx).max()
    m_eig = np.linalg.eigvalsh(fe.M.toarray())
    assert m_eig.min() > 0  # consistent mass, exactly integrated: positive definite
    # total mass: 1ᵀ M 1 per component = Σ_e ρ_e V_e (tet volumes from the vertex coordinates)
    x = mesh.p[:, mesh.t]  # (3, 4, n_el)
    V = np.abs(np.linalg.det(np.moveaxis(x[:, 1:] - x[:, :1], -1, 0))) / 6
    ones_x = (A.dof_components(fe.basis) == 0).astype(float)
    assert ones_x @ fe.M @ ones_x == pytest.approx(np.sum(np.where(group, 1500.0, RHO) * V),
                                                   rel=1e-12)
    k_eig = np.linalg.eigvalsh(K.toarray())
    # six rigid-body modes (to round-off relative to the largest eigenvalue), then positive
    assert np.all(np.abs(k_eig[:6]) < 1e-10 * k_eig[-1]) and k_eig[6] > 1e-6 * k_eig[-1]


@pytest.mark.parametrize("order", [1, 2])
def test_vol_dev_split_sums_to_linear_elasticity(order):
    mesh, group = two_group_cube()
    fe = A.assemble(mesh, group, ("le", "mr"), {"le": LE, "mr": MR_SAME}, order=order)
    lam, mu = mat.lame_parameters(E, NU)
    ref = asm(linear_elasticity(lam, mu), Basis(mesh, A.element(order), intorder=2 * order))
    for g in fe.groups.values():
        assert g.bulk_Pa == pytest.approx(_K, rel=1e-14) and g.shear_Pa == pytest.approx(_MU, rel=1e-14)
    # both groups carry the same elastic constants, so the sum is the homogeneous stiffness
    assert abs(fe.K_reference - ref).max() < 1e-12 * abs(ref).max()
    # and the bookkeeping: LE group in K_elastic, MR group split into K_vol and K_dev['mr']
    le, mr = fe.groups["le"], fe.groups["mr"]
    assert abs(fe.K_elastic - le.K).max() < 1e-12 * abs(ref).max()
    assert abs(fe.K_vol - mr.K_vol).max() < 1e-12 * abs(ref).max()
    assert set(fe.K_dev) == {"mr"} and abs(fe.K_dev["mr"] - mr.K_dev).max() < 1e-12 * abs(ref).max()
    # K(ω) at ω → ∞: deviatoric MR part scaled by 1/(1 − Σg), the rest unchanged
    Kinf = fe.stiffness(1e12)
    expect = fe.K_elastic + fe.K_vol + fe.K_dev["mr"] / 0.42
    assert abs(Kinf - expect).max() < 1e-8 * abs(ref).max()
    # Rayleigh per group: C = Σ α_g M_g + β_g K_g (reference, long-term stiffness for MR)
    C = 200.0 * le.M + 1e-6 * le.K + 0.012 * mr.K
    assert abs(fe.C_rayleigh - C).max() < 1e-12 * abs(C).max()
    # all operators share one sparsity pattern
    for Mx in (fe.M, fe.C_rayleigh, fe.K_elastic, fe.K_vol, fe.K_dev["mr"]):
        assert np.array_equal(Mx.indptr, fe.M.indptr) and np.array_equal(Mx.indices, fe.M.indices)


def test_node_dofs_and_node_set_dofs():
    mesh = MeshTet.init_tensor(*[np.linspace(0, 0.01, 3)] * 3)
    for order in (1, 2):
        fe = A.assemble_single(mesh, LE, order=order)
        nodes = np.array([0, 5, 7])
        d = fe.node_dofs(nodes)
        assert np.allclose(fe.basis.doflocs[:, d[:, 0]], mesh.p[:, nodes])
        assert np.array_equal(A.dof_components(fe.basis)[d], np.tile([0, 1, 2], (3, 1)))
        face = np.nonzero(np.isclose(mesh.p[0], 0.0))[0]
        got = A.dofs_on_node_set(fe.basis, face)
        ref = np.unique(fe.basis.get_dofs(lambda x: np.isclose(x[0], 0.0)).all())
        assert np.array_equal(got, ref)
        assert got.size == 3 * (9 if order == 1 else 25)  # P2: vertex + edge-midpoint DOFs


def test_cantilever_first_bending_frequency_vs_euler_bernoulli():
    """0.1 × 0.01 × 0.01 m, E = 1 MPa, ν = 0.3, ρ = 1000, P2 at 2.5 mm, clamped at x = 0."""
    L, h = 0.1, 0.01
    mesh = MeshTet.init_tensor(np.linspace(0, L, 41), np.linspace(0, h, 5), np.linspace(0, h, 5))
    fe = A.assemble_single(mesh, mat.LinearElastic(E, NU, RHO), order=2)
    D = fe.basis.get_dofs(lambda x: np.isclose(x[0], 0.0)).all()  # all DOFs of the facets
    free = np.setdiff1d(np.arange(fe.n_dof), D)
    K = fe.K_reference[free][:, free].tocsc()
    M = fe.M[free][:, free].tocsc()
    lam_eb = (1.8751041 ** 2 * np.sqrt(E * h**4 / 12 / (RHO * h * h * L**4))) ** 2
    sigma = 0.8 * lam_eb
    lu = factorize(K - sigma * M)
    op = spla.LinearOperator(K.shape, matvec=lambda b: lu.solve(b).real, dtype=float)
    ev = spla.eigsh(K, k=2, M=M, sigma=sigma, OPinv=op, which="LM", return_eigenvectors=False)
    f1, f_eb = np.sqrt(ev.min()) / (2 * np.pi), np.sqrt(lam_eb) / (2 * np.pi)
    # shear and rotary inertia at L/h = 10 lower f1 by ~0.3 % (measured 5.095 vs 5.109 Hz)
    assert f1 == pytest.approx(f_eb, rel=0.02)
    assert f1 < f_eb
