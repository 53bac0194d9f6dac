"""Per-element internal force and element matrices of the finite-strain groups, unassembled:
what ``fe_core.reduced_assembly`` scatters onto its fixed sparsity pattern. The elements and
laws are ``fe_core.hyperelastic``'s (``group_response`` is the assembled reference); the
tangents here are the closed forms of ``fe_core.constitutive``."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .constitutive import (cof3, complex_step_tangent, mr_iso_stress,
                           mr_iso_tangent_closed, mr_stress, mr_tangent_closed,
                           small_strain_stress, svk_stress, svk_tangent, vol_d2U, vol_dU)
from .hyperelastic import (ElementGroup, ElementInversionError, _mixed_local, _scatter_vec,
                           _stiffness, checked_deformation)
from .materials import LinearElastic


@dataclass(frozen=True)
class LocalResponse:
    """One group's internal force (global length, scattered exactly as ``group_response``
    scatters it) and its element matrices before assembly: ``dofs`` (E, m) global indices
    (displacements, then the element's pressures for 'mixed_up'), ``K_local`` (E, m, m) or
    None. For ``fe_core.reduced_assembly``, which scatters them onto a fixed pattern."""
    force: np.ndarray
    dofs: np.ndarray
    K_local: np.ndarray | None
    min_J: float


def local_response(group: ElementGroup, u: np.ndarray, need_tangent: bool = True
                   ) -> LocalResponse:
    """``group_response`` without the sparse assembly and with the closed-form tangents
    (``fe_core.constitutive.svk_tangent``, ``mr_iso_tangent_closed``, ``mr_tangent_closed``;
    small strain keeps the complex step): the same force bit for bit, the element
    matrices equal to ``group_response``'s to round-off (tests/fe_core/test_fast_assembly.py).
    No energy. Raises ElementInversionError as ``group_response`` does."""
    ndof = len(u)
    F, J, min_J = checked_deformation(group, u)
    w = group.weights
    mat = group.material
    E, n = group.dofs.shape
    Kl = None
    if isinstance(mat, LinearElastic):
        if group.kinematics == "svk":
            P = svk_stress(F, mat)
            tan = (lambda G: svk_tangent(G, mat))
        else:
            P = small_strain_stress(F, mat)
            tan = (lambda G: complex_step_tangent(lambda X: small_strain_stress(X, mat), G))
        floc = np.einsum("eq,eqiJ,eqaJ->eai", w, P, group.grad, optimize=True)
        if need_tangent:
            Kl = _stiffness(group, tan(F), w)
        return LocalResponse(_scatter_vec(group.dofs, floc, ndof), group.dofs, Kl, min_J)
    if group.formulation == "mixed_up":
        kap = group.pressure_scale
        pdofs = group.pressure_dofs.reshape(E, -1)
        n_p = pdofs.shape[1]
        p_e = kap[:, None] * np.asarray(u)[pdofs]
        _, fu, fp, Kiso_loc, Kgeo, Gup, Kpp = _mixed_local(
            group, u, F, J, p_e, need_tangent, iso_tangent=mr_iso_tangent_closed)
        dofs = np.concatenate([group.dofs, pdofs], axis=1)
        f = _scatter_vec(dofs, np.concatenate([fu, kap[:, None] * fp], axis=1), ndof)
        if need_tangent:
            Kl = np.empty((E, n + n_p, n + n_p))
            Kl[:, :n, :n] = Kgeo + Kiso_loc
            Kl[:, :n, n:] = kap[:, None, None] * Gup
            Kl[:, n:, :n] = np.swapaxes(Kl[:, :n, n:], 1, 2)
            Kl[:, n:, n:] = kap[:, None, None] ** 2 * Kpp
        return LocalResponse(f, dofs, Kl, min_J)
    if group.formulation == "displacement":
        P = mr_stress(F, mat)
        floc = np.einsum("eq,eqiJ,eqaJ->eai", w, P, group.grad, optimize=True)
        if need_tangent:
            Kl = _stiffness(group, mr_tangent_closed(F, mat), w)
        return LocalResponse(_scatter_vec(group.dofs, floc, ndof), group.dofs, Kl, min_J)
    # mean dilatation (group_response's last branch, with the closed-form isochoric tangent)
    V = w.sum(axis=1)
    theta = np.sum(w * J, axis=1) / V
    if not np.all(theta > 0):
        raise ElementInversionError(f"group {group.name!r}: element volume ratio θ ≤ 0")
    Up, Upp = vol_dU(theta, mat), vol_d2U(theta, mat)
    cof = cof3(F)
    c = np.einsum("eqiJ,eqaJ->eqai", cof, group.grad, optimize=True)
    g = np.einsum("eq,eqai->eai", w, c)
    P_iso = mr_iso_stress(F, mat)
    floc = (np.einsum("eq,eqiJ,eqaJ->eai", w, P_iso, group.grad, optimize=True)
            + Up[:, None, None] * g)
    if need_tangent:
        Kiso_loc = _stiffness(group, mr_iso_tangent_closed(F, mat), w)
        gf = g.reshape(E, n)
        wJ = w / J
        H = (np.einsum("eq,eqai,eqbk->eaibk", wJ, c, c, optimize=True)
             - np.einsum("eq,eqbi,eqak->eaibk", wJ, c, c, optimize=True)).reshape(E, n, n)
        Kl = Kiso_loc + ((Upp / V)[:, None, None] * gf[:, :, None] * gf[:, None, :]
                         + Up[:, None, None] * H)
    return LocalResponse(_scatter_vec(group.dofs, floc, ndof), group.dofs, Kl, min_J)


