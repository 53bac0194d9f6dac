"""The covering layer continuum (fe_core.covering_layer) against the exact plane-strain
solution of a bonded elastic layer under a cosine pressure."""
import numpy as np
import pytest
import scipy.linalg as sl

from fe_core.covering_layer import box_layer_mesh, cylinder_layer_mesh, layer_displacement

MU = 2.0 * (448407.0 + 563.0)       # Table 1 covering, μ_c = 2 (C10 + C01)


def exact_compression(mu, lam, k, t, p0):
    """Compression at a crest of a layer 0 ≤ y ≤ t bonded at y = 0 (u = v = 0), loaded at y = t
    by σ_yy = −p0 cos kx, σ_xy = 0 (plane strain): u = U(y) sin kx, v = V(y) cos kx in
    Navier's equations give a constant-coefficient ODE for z = (U, V, U', V'), integrated
    exactly by the matrix exponential; the two top conditions fix U'(0), V'(0)."""
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    A[2, 0] = (lam + 2 * mu) * k * k / mu
    A[2, 3] = (lam + mu) * k / mu
    A[3, 1] = mu * k * k / (lam + 2 * mu)
    A[3, 2] = -(lam + mu) * k / (lam + 2 * mu)
    E = sl.expm(A * t)[:, 2:]
    top = np.array([E[2] - k * E[1],                          # σ_xy ∝ U' − k V = 0
                    lam * k * E[0] + (lam + 2 * mu) * E[3]])  # σ_yy = λ(kU + V') + 2μV'
    ab = np.linalg.solve(top, [0.0, -p0])
    return -(E @ ab)[1]


@pytest.mark.parametrize("bulk", [2.0 / 1e-9, 3.0 * MU])   # Table 1's D1; a compressible one
def test_bonded_layer_under_cosine_pressure_matches_the_exact_solution(bulk):
    t, half, p0 = 1.5e-3, 10e-3, 1.0e5
    k = np.pi / half
    lam = bulk - 2.0 * MU / 3.0
    ly = half / 20
    mesh = box_layer_mesh(half, ly, t, 20, 1, 4)
    u = layer_displacement(
        mesh, MU, bulk,
        traction=lambda x: np.array([0 * x[0], 0 * x[0], -p0 * np.cos(k * x[0])]),
        bonded=lambda x: x[2] < 1e-12, loaded=lambda x: x[2] > t - 1e-12,
        probe_points_m=np.array([[0.0, ly / 2, t]]),
        symmetry=[(lambda x: (x[0] < 1e-12) | (x[0] > half - 1e-12), 0),   # crest, trough
                  (lambda x: (x[1] < 1e-12) | (x[1] > ly - 1e-12), 1)])    # plane strain
    w = exact_compression(MU, lam, k, t, p0)
    # 20 × 4 P2–P1 elements: measured 0.05 % (Table 1) off the exact value; 0.5 % allowed
    assert -u[0, 2] == pytest.approx(w, rel=5e-3)
    if bulk > 1e8:
        # and the bonded, nearly incompressible layer is far stiffer than the Winkler law
        # t_N = 3 μ h / t the finger's contact uses (exact: 6.3× at this wavelength)
        assert w < 0.2 * p0 * t / (3.0 * MU)


def test_cylinder_layer_mesh_spans_the_covering():
    m = cylinder_layer_mesh((-0.5, 1.0), (-0.01, 0.01), 0.020, 0.0015, 1e-3, 2)
    r = np.hypot(m.p[0], m.p[1])
    assert r.min() == pytest.approx(0.020, abs=1e-12)
    assert r.max() == pytest.approx(0.0215, abs=1e-12)
    theta = np.arctan2(m.p[1], m.p[0])
    assert theta.min() == pytest.approx(-0.5) and theta.max() == pytest.approx(1.0)


def test_bonded_layer_stiffness_equals_the_traction_solve_it_condenses():
    """K_L⁻¹ F (bump-weighted mean displacements) against an independent path: the same
    forces as a traction field through ``layer_displacement`` (skfem's LinearForm, point
    probes), averaged over each bump by a polar quadrature of its own."""
    from fe_core.covering_layer import bonded_layer_stiffness, bump_radius_m, cylinder_layer_mesh
    R_h, t = 0.020, 0.0015
    R = R_h + t
    th = np.array([0.0, 0.12, 0.05])
    z = np.array([0.0, 0.001, -0.004])
    pts = np.column_stack([R * np.cos(th), R * np.sin(th), z])
    areas = np.array([4e-6, 2e-6, 3e-6])
    bulk = 2.0 / 1e-9
    K_L = bonded_layer_stiffness(pts, areas, R_h, t, MU, bulk, h_m=0.7e-3)
    assert np.allclose(K_L, K_L.T, rtol=0, atol=1e-9 * np.abs(K_L).max())
    assert np.linalg.eigvalsh(K_L).min() > 0
    F = np.array([0.0, 0.0, 0.0, -0.3, 0.1, 0.05, 0.2, -0.4, 0.0])     # N, nodes × (x, y, z)
    mean_u = np.linalg.solve(K_L, F).reshape(3, 3)
    rho = bump_radius_m(areas)
    norm = np.pi * rho ** 2 * (0.5 - 2.0 / np.pi ** 2)
    c = np.column_stack([th * R, z])

    def traction(X):
        shp = X.shape[1:]
        P = X.reshape(3, -1)
        q = np.column_stack([np.arctan2(P[1], P[0]) * R, P[2]])
        d = np.linalg.norm(q[:, None, :] - c[None], axis=2)
        phi = np.where(d < rho, 0.5 * (1 + np.cos(np.pi * d / rho)), 0.0) / norm
        return (phi @ F.reshape(3, 3)).T.reshape((3,) + shp)

    # polar quadrature of each bump: Gauss–Legendre in r, uniform in angle
    xr, wr = np.polynomial.legendre.leggauss(8)
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    probes, weights = [], []
    r_in = R - 2 * (0.7e-3) ** 2 / (8 * R)
    for j in range(3):
        r = 0.5 * rho[j] * (xr + 1)
        w = 0.5 * rho[j] * wr * r * 0.5 * (1 + np.cos(np.pi * r / rho[j]))
        s = c[j, 0] + np.outer(r, np.cos(ang)).ravel()
        zz = c[j, 1] + np.outer(r, np.sin(ang)).ravel()
        probes.append(np.column_stack([r_in * np.cos(s / R), r_in * np.sin(s / R), zz]))
        weights.append(np.repeat(w, ang.size) / (np.repeat(w, ang.size).sum()))
    margin = 6 * t
    mesh = cylinder_layer_mesh((th.min() - margin / R, th.max() + margin / R),
                               (z.min() - margin, z.max() + margin), R_h, t, 0.7e-3, 3)
    u = layer_displacement(mesh, MU, bulk, traction,
                           bonded=lambda X: np.hypot(X[0], X[1]) < R_h + 0.05 * t,
                           loaded=lambda X: np.hypot(X[0], X[1]) > R - 0.05 * t,
                           probe_points_m=np.vstack(probes))
    k = 24 * 8
    ref = np.array([weights[j] @ u[j * k:(j + 1) * k] for j in range(3)])
    # two quadratures of the same bumps on a 0.7 mm mesh: measured 0.5 % of the largest
    # displacement apart; 3 % allowed
    assert np.abs(mean_u - ref).max() < 0.03 * np.abs(ref).max()


def test_a_thin_compressible_layer_is_the_local_spring_law():
    """A layer much thinner than the load's extent deforms locally: under a bump load p = F φ /
    ∫φ, w = p t / (λ + 2μ) normal and t/μ in shear, so the bump-weighted mean displacement of
    an isolated node is F (t / M) ∫φ² / (∫φ)² — the thin-layer limit that the Winkler law
    is (with M = 3μ for free lateral faces instead of the bonded layer's λ + 2μ)."""
    from fe_core.covering_layer import bonded_layer_stiffness, bump_radius_m
    R_h, t, nu = 0.020, 0.05e-3, 0.2
    mu = MU
    bulk = 2 * mu * (1 + nu) / (3 * (1 - 2 * nu))
    M = bulk + 4 * mu / 3
    area = 3e-6
    R = R_h + t
    K_L = bonded_layer_stiffness(np.array([[R, 0.0, 0.0]]), np.array([area]), R_h, t, mu, bulk,
                                 h_m=0.35e-3, n_through=2)
    rho = bump_radius_m(np.array([area]))[0]
    r, w = np.polynomial.legendre.leggauss(40)
    r = 0.5 * rho * (r + 1)
    phi = 0.5 * (1 + np.cos(np.pi * r / rho))
    I1 = np.sum(0.5 * rho * w * phi * 2 * np.pi * r)
    I2 = np.sum(0.5 * rho * w * phi ** 2 * 2 * np.pi * r)
    G = np.linalg.inv(K_L)
    # x is the normal at θ = 0; y, z tangential. t/ρ = 0.025: measured 0.12 % (normal), 0.04 /
    # 0.15 % (shear y / z) off the limit; 2 % allowed
    assert G[0, 0] == pytest.approx(t / M * I2 / I1 ** 2, rel=0.02)
    assert G[1, 1] == pytest.approx(t / mu * I2 / I1 ** 2, rel=0.02)
    assert G[2, 2] == pytest.approx(t / mu * I2 / I1 ** 2, rel=0.02)
