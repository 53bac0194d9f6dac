"""Material-point laws of the finger's solids: generalised Mooney–Rivlin (eq. 1), St Venant–Kirchhoff
and small-strain linear elasticity, with their tangents.

All functions are vectorised over any leading batch shape (last two axes = 3×3) and work on
complex arrays, which the complex-step tangent needs. The element groups that integrate them
over the mesh are in ``fe_core.hyperelastic``.

Eq. 1 of the paper, with Ī1 = J^(-2/3) I1, Ī2 = J^(-4/3) I2, I1 = tr C, I2 = ½(I1² − tr C²),
C = FᵀF, J = det F::

    W(F) = W_iso(F) + U(J)                                                      (J/m³ = Pa)
    W_iso = C10 (Ī1 − 3) + C01 (Ī2 − 3) + C11 (Ī1 − 3)(Ī2 − 3)
    U(J)  = (J − 1)²/D1 + (J − 1)⁴/D2

First Piola stress P = ∂W/∂F (Pa); Cauchy stress σ = P Fᵀ / J, which is eq. 2 written with F.
Tangent A_iJkL = ∂P_iJ/∂F_kL (Pa) by the complex-step derivative (exact to round-off because P
is analytic in F; no subtractive cancellation, so no step size to tune). At F = I it equals
linear elasticity with μ = 2 (C10 + C01) and K = 2/D1.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from .materials import LinearElastic, MooneyRivlin

__all__ = [
    "det3", "cof3", "mr_iso_energy", "mr_iso_stress", "vol_energy", "vol_dU", "vol_d2U",
    "mr_energy", "mr_stress", "mr_tangent", "mr_iso_tangent", "cauchy_stress",
    "svk_energy", "svk_stress", "small_strain_energy", "small_strain_stress", "lame",
    "complex_step_tangent", "linear_tangent",
]


# ----------------------------------------------------------------------------------------------
# 3×3 algebra that also works on complex arrays (needed by the complex-step tangent)
# ----------------------------------------------------------------------------------------------

def det3(F: np.ndarray) -> np.ndarray:
    """det F for (..., 3, 3) arrays (explicit formula: fast and complex-safe)."""
    return (F[..., 0, 0] * (F[..., 1, 1] * F[..., 2, 2] - F[..., 1, 2] * F[..., 2, 1])
            - F[..., 0, 1] * (F[..., 1, 0] * F[..., 2, 2] - F[..., 1, 2] * F[..., 2, 0])
            + F[..., 0, 2] * (F[..., 1, 0] * F[..., 2, 1] - F[..., 1, 1] * F[..., 2, 0]))


def cof3(F: np.ndarray) -> np.ndarray:
    """Cofactor matrix cof F = J F⁻ᵀ = ∂J/∂F for (..., 3, 3) arrays."""
    c = np.empty_like(F)
    c[..., 0, 0] = F[..., 1, 1] * F[..., 2, 2] - F[..., 1, 2] * F[..., 2, 1]
    c[..., 0, 1] = F[..., 1, 2] * F[..., 2, 0] - F[..., 1, 0] * F[..., 2, 2]
    c[..., 0, 2] = F[..., 1, 0] * F[..., 2, 1] - F[..., 1, 1] * F[..., 2, 0]
    c[..., 1, 0] = F[..., 0, 2] * F[..., 2, 1] - F[..., 0, 1] * F[..., 2, 2]
    c[..., 1, 1] = F[..., 0, 0] * F[..., 2, 2] - F[..., 0, 2] * F[..., 2, 0]
    c[..., 1, 2] = F[..., 0, 1] * F[..., 2, 0] - F[..., 0, 0] * F[..., 2, 1]
    c[..., 2, 0] = F[..., 0, 1] * F[..., 1, 2] - F[..., 0, 2] * F[..., 1, 1]
    c[..., 2, 1] = F[..., 0, 2] * F[..., 1, 0] - F[..., 0, 0] * F[..., 1, 2]
    c[..., 2, 2] = F[..., 0, 0] * F[..., 1, 1] - F[..., 0, 1] * F[..., 1, 0]
    return c


def _T(A: np.ndarray) -> np.ndarray:
    return np.swapaxes(A, -1, -2)


def _tr(A: np.ndarray) -> np.ndarray:
    return A[..., 0, 0] + A[..., 1, 1] + A[..., 2, 2]


# ----------------------------------------------------------------------------------------------
# Mooney–Rivlin (eq. 1)
# ----------------------------------------------------------------------------------------------

def _inv_D(D: float, name: str, required: bool) -> float:
    """1/D in Pa; D2 ≤ 0 or ∞ means 'no quartic term'; D1 must be finite and > 0."""
    if np.isfinite(D) and D > 0:
        return 1.0 / D
    if required:
        raise ValueError(f"{name} = {D} Pa⁻¹: a positive compressibility is required "
                         "(the formulation is displacement-based with a penalty bulk term)")
    return 0.0


def _invariants_bar(F: np.ndarray):
    C = _T(F) @ F
    I1 = _tr(C)
    I2 = 0.5 * (I1 * I1 - _tr(C @ C))
    J = det3(F)
    return C, I1, I2, J


def mr_iso_energy(F: np.ndarray, mat: MooneyRivlin) -> np.ndarray:
    """Isochoric energy W_iso(F) = C10(Ī1−3) + C01(Ī2−3) + C11(Ī1−3)(Ī2−3) (Pa)."""
    _, I1, I2, J = _invariants_bar(F)
    a = J ** (-2.0 / 3.0) * I1 - 3.0
    b = J ** (-4.0 / 3.0) * I2 - 3.0
    return mat.C10_Pa * a + mat.C01_Pa * b + mat.C11_Pa * a * b


def mr_iso_stress(F: np.ndarray, mat: MooneyRivlin) -> np.ndarray:
    """P_iso = W1 ∂Ī1/∂F + W2 ∂Ī2/∂F (Pa), with W1 = C10 + C11(Ī2−3), W2 = C01 + C11(Ī1−3),

    ∂Ī1/∂F = J^(-2/3) (2F − ⅔ I1 F⁻ᵀ),  ∂Ī2/∂F = J^(-4/3) (2 I1 F − 2 F C − ⁴⁄₃ I2 F⁻ᵀ).
    """
    C, I1, I2, J = _invariants_bar(F)
    Finv_T = cof3(F) / J[..., None, None]
    j23 = J ** (-2.0 / 3.0)
    j43 = j23 * j23
    a = j23 * I1 - 3.0
    b = j43 * I2 - 3.0
    W1 = mat.C10_Pa + mat.C11_Pa * b
    W2 = mat.C01_Pa + mat.C11_Pa * a
    dI1 = j23[..., None, None] * (2.0 * F - (2.0 / 3.0) * I1[..., None, None] * Finv_T)
    dI2 = j43[..., None, None] * (2.0 * I1[..., None, None] * F - 2.0 * F @ C
                                  - (4.0 / 3.0) * I2[..., None, None] * Finv_T)
    return W1[..., None, None] * dI1 + W2[..., None, None] * dI2


def vol_energy(J, mat: MooneyRivlin):
    """U(J) = (J−1)²/D1 + (J−1)⁴/D2 (Pa)."""
    k1, k2 = _inv_D(mat.D1_per_Pa, "D1", True), _inv_D(mat.D2_per_Pa, "D2", False)
    d = J - 1.0
    return k1 * d ** 2 + k2 * d ** 4


def vol_dU(J, mat: MooneyRivlin):
    """Pressure-like derivative U'(J) = 2(J−1)/D1 + 4(J−1)³/D2 (Pa); p = U'(θ)."""
    k1, k2 = _inv_D(mat.D1_per_Pa, "D1", True), _inv_D(mat.D2_per_Pa, "D2", False)
    d = J - 1.0
    return 2.0 * k1 * d + 4.0 * k2 * d ** 3


def vol_d2U(J, mat: MooneyRivlin):
    """U''(J) = 2/D1 + 12(J−1)²/D2 (Pa); at J = 1 the bulk modulus K = 2/D1."""
    k1, k2 = _inv_D(mat.D1_per_Pa, "D1", True), _inv_D(mat.D2_per_Pa, "D2", False)
    d = J - 1.0
    return 2.0 * k1 + 12.0 * k2 * d ** 2


def mr_energy(F: np.ndarray, mat: MooneyRivlin) -> np.ndarray:
    """Full eq. 1: W = W_iso(F) + U(det F) (Pa)."""
    return mr_iso_energy(F, mat) + vol_energy(det3(F), mat)


def mr_stress(F: np.ndarray, mat: MooneyRivlin) -> np.ndarray:
    """First Piola stress P = ∂W/∂F = P_iso + U'(J) cof F (Pa)."""
    return mr_iso_stress(F, mat) + vol_dU(det3(F), mat)[..., None, None] * cof3(F)


def cauchy_stress(F: np.ndarray, P: np.ndarray) -> np.ndarray:
    """σ = P Fᵀ / J (Pa); for eq. 1 this equals eq. 2, σ = (2/J) F ∂U/∂C Fᵀ."""
    return P @ _T(F) / det3(F)[..., None, None]


# ----------------------------------------------------------------------------------------------
# Linear elastic solids
# ----------------------------------------------------------------------------------------------

def lame(mat: LinearElastic) -> tuple[float, float]:
    """Lamé constants (λ, μ) in Pa from E and ν."""
    E, nu = mat.E_Pa, mat.nu
    return E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))


def svk_energy(F: np.ndarray, mat: LinearElastic) -> np.ndarray:
    """St Venant–Kirchhoff W = λ/2 (tr E)² + μ E:E, E = ½(FᵀF − I) (Pa)."""
    lam, mu = lame(mat)
    E = 0.5 * (_T(F) @ F - np.eye(3))
    return 0.5 * lam * _tr(E) ** 2 + mu * np.sum(E * E, axis=(-2, -1))


def svk_stress(F: np.ndarray, mat: LinearElastic) -> np.ndarray:
    """P = F S, S = λ tr(E) I + 2μ E (Pa)."""
    lam, mu = lame(mat)
    E = 0.5 * (_T(F) @ F - np.eye(3))
    S = lam * _tr(E)[..., None, None] * np.eye(3) + 2.0 * mu * E
    return F @ S


def small_strain_energy(F: np.ndarray, mat: LinearElastic) -> np.ndarray:
    """W = λ/2 (tr ε)² + μ ε:ε with ε = sym(F − I) (Pa). Not frame invariant (linear checks)."""
    lam, mu = lame(mat)
    G = F - np.eye(3)
    eps = 0.5 * (G + _T(G))
    return 0.5 * lam * _tr(eps) ** 2 + mu * np.sum(eps * eps, axis=(-2, -1))


def small_strain_stress(F: np.ndarray, mat: LinearElastic) -> np.ndarray:
    """σ = λ tr(ε) I + 2μ ε (Pa), used as P."""
    lam, mu = lame(mat)
    G = F - np.eye(3)
    eps = 0.5 * (G + _T(G))
    return lam * _tr(eps)[..., None, None] * np.eye(3) + 2.0 * mu * eps


# ----------------------------------------------------------------------------------------------
# Tangents
# ----------------------------------------------------------------------------------------------

def complex_step_tangent(stress: Callable[[np.ndarray], np.ndarray], F: np.ndarray,
                         h: float = 1e-30) -> np.ndarray:
    """A_iJkL = ∂P_iJ/∂F_kL = Im P(F + i h e_k⊗e_L)/h, shape (..., 3, 3, 3, 3) (Pa).

    ``stress`` must be analytic (no abs, no conj); the derivative is then exact to round-off.
    The nine perturbations are evaluated one at a time to keep memory at one batch of P.
    """
    F = np.asarray(F, dtype=float)
    A = np.empty(F.shape[:-2] + (3, 3, 3, 3))
    Fc = F.astype(complex)
    for k in range(3):
        for L in range(3):
            Fc[..., k, L] += 1j * h
            A[..., :, :, k, L] = stress(Fc).imag / h
            Fc[..., k, L] = F[..., k, L]
    return A


def mr_tangent(F: np.ndarray, mat: MooneyRivlin) -> np.ndarray:
    """∂P/∂F of the full eq. 1 (Pa), (..., 3, 3, 3, 3)."""
    return complex_step_tangent(lambda G: mr_stress(G, mat), F)


def mr_iso_tangent(F: np.ndarray, mat: MooneyRivlin) -> np.ndarray:
    """∂P_iso/∂F (Pa), (..., 3, 3, 3, 3)."""
    return complex_step_tangent(lambda G: mr_iso_stress(G, mat), F)


def linear_tangent(mu: float, K: float) -> np.ndarray:
    """Isotropic small-strain elasticity tensor C_iJkL = λ δ_iJ δ_kL + μ(δ_ik δ_JL + δ_iL δ_Jk)."""
    d = np.eye(3)
    lam = K - 2.0 * mu / 3.0
    return (lam * np.einsum("ij,kl->ijkl", d, d)
            + mu * (np.einsum("ik,jl->ijkl", d, d) + np.einsum("il,jk->ijkl", d, d)))


# ----------------------------------------------------------------------------------------------
# Closed-form tangents (the fast element kernels; equal to the complex-step ones to round-off)
# ----------------------------------------------------------------------------------------------
# Why: the complex-step tangent evaluates the stress nine times in complex arithmetic, which
# was a third of the preload's assembly time (bench/bench_newton_profile.py). The formulas
# below are the same derivatives written out; tests/fe_core/test_fast_assembly.py checks them
# against the complex step to 1e-12 relative.

def _outer(X, Y):
    """X_iJ Y_kL as (..., 3, 3, 3, 3)."""
    return X[..., :, :, None, None] * Y[..., None, None, :, :]


def _cross(X, Y):
    """X_iL Y_kJ as (..., 3, 3, 3, 3) [i, J, k, L]."""
    return X[..., :, None, None, :] * _T(Y)[..., None, :, :, None]


_I4 = np.einsum("ik,JL->iJkL", np.eye(3), np.eye(3))    # δ_ik δ_JL


def _delta_ik(X):
    """δ_ik X_JL as (..., 3, 3, 3, 3) [i, J, k, L]."""
    e = np.eye(3)
    return e[:, None, :, None] * X[..., None, :, None, :]


def _delta_JL(X):
    """X_ik δ_JL as (..., 3, 3, 3, 3) [i, J, k, L]."""
    e = np.eye(3)
    return X[..., :, None, :, None] * e[:, None, :]


def svk_tangent(F: np.ndarray, mat: LinearElastic) -> np.ndarray:
    """∂P/∂F of St Venant–Kirchhoff (Pa), (..., 3, 3, 3, 3)::

        A_iJkL = δ_ik S_JL + λ F_iJ F_kL + μ F_iL F_kJ + μ (F Fᵀ)_ik δ_JL
    """
    lam, mu = lame(mat)
    F = np.asarray(F, dtype=float)
    E = 0.5 * (_T(F) @ F - np.eye(3))
    S = lam * _tr(E)[..., None, None] * np.eye(3) + 2.0 * mu * E
    B = F @ _T(F)
    return _delta_ik(S) + lam * _outer(F, F) + mu * _cross(F, F) + mu * _delta_JL(B)


def mr_iso_tangent_closed(F: np.ndarray, mat: MooneyRivlin) -> np.ndarray:
    """∂P_iso/∂F (Pa), (..., 3, 3, 3, 3), in closed form (``mr_iso_tangent`` by the complex
    step is the reference). With D1 = ∂Ī1/∂F, D2 = ∂Ī2/∂F (``mr_iso_stress``), H = F⁻ᵀ::

        A = W1 ∂D1/∂F + W2 ∂D2/∂F + C11 (D1 ⊗ D2 + D2 ⊗ D1)
        ∂D1/∂F = J^(-2/3) [2 I − ⁴⁄₃ (F⊗H + H⊗F) + ⁴⁄₉ I1 H⊗H + ⅔ I1 H⊠H]
        ∂D2/∂F = −⁴⁄₃ D2⊗H + J^(-4/3) [4 F⊗F + 2 I1 I − 2 (δ C + F⊠F + B δ)
                                        − ⁴⁄₃ H⊗(2 I1 F − 2 F C) + ⁴⁄₃ I2 H⊠H]

    (X⊗Y)_iJkL = X_iJ Y_kL, (X⊠Y)_iJkL = X_iL Y_kJ, I = δ_ik δ_JL, (δ C)_iJkL = δ_ik C_LJ,
    (B δ)_iJkL = (F Fᵀ)_ik δ_JL.
    """
    F = np.asarray(F, dtype=float)
    C, I1, I2, J = _invariants_bar(F)
    H = cof3(F) / J[..., None, None]
    j23 = J ** (-2.0 / 3.0)
    j43 = j23 * j23
    a = j23 * I1 - 3.0
    b = j43 * I2 - 3.0
    W1 = mat.C10_Pa + mat.C11_Pa * b
    W2 = mat.C01_Pa + mat.C11_Pa * a
    FC = F @ C
    B = F @ _T(F)
    x = (..., None, None)
    D1 = j23[x] * (2.0 * F - (2.0 / 3.0) * I1[x] * H)
    D2 = j43[x] * (2.0 * I1[x] * F - 2.0 * FC - (4.0 / 3.0) * I2[x] * H)
    y = (..., None, None, None, None)
    HH = _outer(H, H)
    HxH = _cross(H, H)
    dD1 = j23[y] * (2.0 * _I4 - (4.0 / 3.0) * (_outer(F, H) + _outer(H, F))
                    + (4.0 / 9.0) * I1[y] * HH + (2.0 / 3.0) * I1[y] * HxH)
    dD2 = (-(4.0 / 3.0) * _outer(D2, H)
           + j43[y] * (4.0 * _outer(F, F) + 2.0 * I1[y] * _I4
                       - 2.0 * (_delta_ik(_T(C)) + _cross(F, F) + _delta_JL(B))
                       - (4.0 / 3.0) * _outer(H, 2.0 * I1[x] * F - 2.0 * FC)
                       + (4.0 / 3.0) * I2[y] * HxH))
    A = W1[y] * dD1 + W2[y] * dD2
    if mat.C11_Pa != 0.0:
        A = A + mat.C11_Pa * (_outer(D1, D2) + _outer(D2, D1))
    return A


def mr_tangent_closed(F: np.ndarray, mat: MooneyRivlin) -> np.ndarray:
    """∂P/∂F of the full eq. 1 (Pa) in closed form: the isochoric part plus, with H = F⁻ᵀ,
    ∂(U'(J) cof F)/∂F = (U'' J² + U' J) H⊗H − U' J H⊠H."""
    F = np.asarray(F, dtype=float)
    J = det3(F)
    H = cof3(F) / J[..., None, None]
    Up, Upp = vol_dU(J, mat), vol_d2U(J, mat)
    y = (..., None, None, None, None)
    return (mr_iso_tangent_closed(F, mat) + (Upp * J * J + Up * J)[y] * _outer(H, H)
            - (Up * J)[y] * _cross(H, H))
