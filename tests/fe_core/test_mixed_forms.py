"""The prototype mixed u–p pairs of fe_core.mixed_forms against analytic references."""
from __future__ import annotations

import numpy as np
import pytest
from skfem import Basis, MeshTet

from fe_core import mixed_forms as mf
from fe_core.assembly import dof_components
from fe_core.materials import MooneyRivlin

# Table 1 distal soft tissue, D1 = 0.001 MPa⁻¹ = 1e-9 Pa⁻¹: K/μ = 2e9 / 3408 ≈ 5.9e5
TISSUE = MooneyRivlin(C10_Pa=1704.0, C01_Pa=0.0, C11_Pa=8160.0, D1_per_Pa=1e-9,
                      D2_per_Pa=1e-9, density_kg_m3=2000.0)
ALL = tuple(mf.PAIRS)


def _static_solve(mesh, material, pair, fixed_value):
    """Static solve with the displacement DOFs in ``fixed_value(basis)`` (dofs, values)
    prescribed; returns (basis, operators, solution, Z)."""
    ops = mf.segment_operators(mesh, np.zeros(mesh.t.shape[1], int), ("body",),
                               {"body": material}, pair)
    Z = ops.matrix(0.0).tocsc().real
    dofs, vals = fixed_value(ops.basis)
    x = np.zeros(Z.shape[0])
    x[dofs] = vals
    free = np.setdiff1d(np.arange(Z.shape[0]), dofs)
    import scipy.sparse.linalg as spla
    x[free] = spla.spsolve(Z[free][:, free].tocsc(), -(Z[free][:, dofs] @ vals))
    return ops, x, Z


@pytest.mark.parametrize("pair", ALL)
def test_confined_compression_patch(pair):
    """Confined compression of a cube (u·n = 0 on the four sides and the base, top pressed
    down by δ): the exact field u_z = −δ z / L is in every displacement space and its
    dilatation is constant, so every pair must give the exact reaction
    F = (K + 4μ/3) δ L (the P-wave modulus times δ/L times the area L²)."""
    L, delta = 0.01, 1e-5
    mesh = MeshTet.init_tensor(*[np.linspace(0, L, 3)] * 3)

    def bc(basis):
        comp = dof_components(basis)
        x = basis.doflocs
        on = {}
        for c in range(3):
            sel = (comp == c) & (np.isclose(x[c], 0.0) | (np.isclose(x[c], L) & (c < 2)))
            on.update({int(d): 0.0 for d in np.flatnonzero(sel)})
        top = np.flatnonzero((comp == 2) & np.isclose(x[2], L))
        on.update({int(d): -delta for d in top})
        d = np.array(sorted(on))
        return d, np.array([on[k] for k in d])

    ops, x, Z = _static_solve(mesh, TISSUE, pair, bc)
    comp = dof_components(ops.basis)
    top = np.flatnonzero((comp == 2) & np.isclose(ops.basis.doflocs[2], L))
    reaction = -(Z[top] @ x).sum()
    K, mu = 2.0 / TISSUE.D1_per_Pa, 2.0 * TISSUE.C10_Pa
    exact = (K + 4.0 * mu / 3.0) * delta * L
    # round-off only: the field is exact; K/μ ≈ 6e5 costs ~6 digits of the solve's 16
    assert reaction == pytest.approx(exact, rel=1e-8)


def _cantilever_tip(pair, ratio, nx=10, ny=2):
    """Tip deflection / incompressible Timoshenko value of a 100 × 10 × 10 mm clamped
    cantilever (K/μ = ratio, μ = 3400 Pa) under a small transverse tip load (the reference of
    tests/fe_core/test_hyperelastic.py's locking test)."""
    mu, L, H = 3400.0, 0.1, 0.01
    mat = MooneyRivlin(mu / 2, 0.0, 0.0, 2 / (ratio * mu), 0.0, 1000.0)
    m = MeshTet.init_tensor(np.linspace(0, L, nx + 1), np.linspace(0, H, ny + 1),
                            np.linspace(0, H, ny + 1))
    ops = mf.segment_operators(m, np.zeros(m.t.shape[1], int), ("body",), {"body": mat}, pair)
    Z = ops.matrix(0.0).tocsc().real
    b = ops.basis
    comp = dof_components(b)
    clamp = np.flatnonzero(np.isclose(b.doflocs[0], 0.0))
    tipface = m.facets_satisfying(lambda x: np.isclose(x[0], L))
    # consistent tip load: a uniform traction of total P in −y on the end face
    from skfem import FacetBasis, LinearForm
    fb = FacetBasis(m, b.elem, facets=tipface, intorder=8)
    P = 1e-6

    @LinearForm
    def load(v, w):
        return -P / (H * H) * v[1]
    f = np.zeros(Z.shape[0])
    f[:ops.n_u] = load.assemble(fb)
    free = np.setdiff1d(np.arange(Z.shape[0]), clamp)
    import scipy.sparse.linalg as spla
    u = np.zeros(Z.shape[0])
    u[free] = spla.spsolve(Z[free][:, free].tocsc(), f[free])
    tip = np.flatnonzero((comp == 1) & np.isclose(b.doflocs[0], L))
    w_tip = -np.average(u[tip], weights=np.abs(f[tip]) + 1e-30)
    kappa = 10 * 1.5 / (12 + 11 * 0.5)  # rectangular section, ν = 1/2
    ref = P * L ** 3 / (3 * 3 * mu * H ** 4 / 12) + P * L / (kappa * mu * H * H)
    return w_tip / ref


def test_cantilever_stable_pairs_do_not_lock():
    """Clamped cantilever, 10 × 2 × 2 cells, tip deflection / incompressible Timoshenko.

    Measured (K/μ = 1e5; 1e7 within 1e-4): P2–P0 1.015, Taylor–Hood 0.960, P2+–P1disc 0.946,
    P2–P1disc 0.871 = plain P2 0.871. On affine tetrahedra div u of a P2 field *is* linear
    and discontinuous, so the P1disc projection is the identity and P2–P1disc is exactly the
    displacement formulation (why the DOLFINx check found it as stiff as full integration).
    On 20 × 4 × 4 cells: 0.985, 0.974, 0.968, 0.943 (all converge; P2 sub-optimally)."""
    r = {p: _cantilever_tip(p, 1e5) for p in ALL}
    r7 = {p: _cantilever_tip(p, 1e7) for p in ALL}
    for p in ("P2-P0", "P2+-P1disc", "P2-P1"):
        assert abs(r[p] - 1.0) < 0.06, p                  # coarse mesh: within 6 %
        assert r7[p] == pytest.approx(r[p], rel=2e-3), p  # independent of K/μ
    # P2–P1disc ≡ full integration (same discrete operator; solve round-off only)
    assert r["P2-P1disc"] == pytest.approx(r["P2-full"], rel=1e-6)
    assert r["P2-P1disc"] < min(r[p] for p in ("P2-P0", "P2+-P1disc", "P2-P1")) - 0.05


def test_inf_sup_unit_cube():
    """Discrete inf–sup constant β_h on the unit cube clamped on x = 0 (so no pressure is in
    the kernel of Bᵀ unless the pair has a spurious mode), structured meshes of n = 1, 2, 3
    cubes per edge (measured: bench/bench_mixed_forms.py --inf-sup).

    Taylor–Hood and P2+–P1disc keep β_h ≈ 0.56 and ≈ 0.35 as h → 0 (stable); P2–P1disc has
    exact kernel modes (checkerboards); P2–P0 has none but its β_h falls like h (0.67, 0.31,
    0.23, 0.18, 0.15, 0.13 for n = 1…6; unstructured gmsh cubes alike): not uniformly
    stable in 3-D, which is why its element pressure oscillates on the finger."""
    beta = {}
    for n in (1, 2, 3):
        m = MeshTet.init_tensor(*[np.linspace(0, 1, n + 1)] * 3)
        for p in ("P2-P0", "P2-P1disc", "P2+-P1disc", "P2-P1"):
            b = Basis(m, mf.PAIRS[p].u_element(), intorder=2)
            clamped = b.get_dofs(lambda x: np.isclose(x[0], 0.0)).all()
            beta[p, n] = mf.inf_sup_constant(m, p, clamped, n_modes=1)[0]
    print({k: round(v, 4) for k, v in beta.items()})
    assert min(beta["P2-P1", n] for n in (2, 3)) > 0.5            # measured 0.565, 0.562
    assert min(beta["P2+-P1disc", n] for n in (2, 3)) > 0.3       # measured 0.370, 0.349
    assert beta["P2-P1disc", 2] < 1e-6 and beta["P2-P1disc", 3] < 1e-6   # spurious modes
    assert beta["P2-P0", 3] < 0.4 * beta["P2-P0", 1]              # measured 0.230 / 0.665
