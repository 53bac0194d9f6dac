"""Finite rotations of the rigid end faces: the exact kinematics behind the linear coupling.

The linear model slaves each end-face DOF to its joint reference point by small-rotation
kinematics, u = u_ref + θ × d with d = x − x_ref (``fe_core.joints.rigid_coupling_rows``):
linear in the unknowns, exact for vibration amplitudes. The static grip rotates the phalanges
by tenths of a radian, and there θ × d stretches a face by √(1 + |θ|²) − 1 (0.5 % at 0.1 rad,
4.4 % at 0.3 rad). The bone behind the face (E = 17.5 GPa) would resist that spurious stretch
with a spurious moment that grows as θ² — larger than the joint moments themselves beyond
~0.05 rad. So the static stage uses the exact rigid motion::

    u_i = u_ref + ((R(θ) − I) d_i)_{c_i},     R(θ) = exp([θ]×)  (Rodrigues)

(θ the reference point's rotation vector, c_i the DOF's component), written as the linear map
plus a correction, u_fe = T q + N(q), N_i = ((R(θ) − I − [θ]×) d_i)_{c_i}: N is O(|θ|²), zero
with zero gradient at q = 0, so the tangent at the undeformed state is the linear model's.

Equilibrium of the reduced unknowns is then R_q = J(q)ᵀ r with the Jacobian J = T + ∂N/∂q, and
the tangent adds the rotations' geometric stiffness::

    K_q = Jᵀ K J + Σ_f A_fᵀ H_f A_f,   H_f = ∂²/∂θ² tr(R(θ_f) S_f),   S_f = Σ_{i∈f} d_i (r_i e_ci)ᵀ

with θ_f = A_f q (linear in q: the joint kinematics compose rotation vectors additively, see
below) and r the full residual force vector (N). First derivatives of R come from the complex
step (R is analytic in θ, so exact to round-off); H_f from central differences of those exact
gradients (relative error ~1e-9, enough for a Newton tangent).

Hinge composition. ``fe_core.model.joint_transform`` gives the distal face the rotation vector
θ_middle + φ n. Rotation vectors do not add like rotations: the relative rotation R_middleᵀ R_distal
then deviates from a pure rotation about n by O(|θ_middle| |φ|) (≈ 1 % of φ at 0.1 rad each).
Every face still moves rigidly, which is what removes the spurious bone stress; the small
off-axis part is a documented approximation of the hinge.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.sparse as sp

__all__ = ["rotation_matrix", "rotation_derivatives", "FaceRotations"]

_H_CS = 1e-30      # complex step (exact first derivative, no cancellation)
_H_FD = 1e-5       # central difference of the exact gradient for the Hessian (rad)


def _skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    o = np.zeros((), dtype=np.result_type(v, float))
    return np.array([[o, -z, y], [z, o, -x], [-y, x, o]])


def rotation_matrix(theta: np.ndarray) -> np.ndarray:
    """R(θ) = I + a [θ]× + b [θ]×², a = sin t / t, b = (1 − cos t)/t², t² = θ·θ (Rodrigues).

    Written in t² (not |θ|) so it stays analytic for complex θ — what the complex-step
    derivatives need; series for t² < 1e-6 (error < 1e-14)."""
    theta = np.asarray(theta)
    x = theta @ theta               # no conjugate: analytic continuation
    if abs(x) < 1e-6:
        a = 1.0 - x / 6.0 + x * x / 120.0
        b = 0.5 - x / 24.0 + x * x / 720.0
    else:
        t = np.sqrt(x)
        a = np.sin(t) / t
        b = (1.0 - np.cos(t)) / x
    W = _skew(theta)
    return np.eye(3) + a * W + b * (W @ W)


def rotation_derivatives(theta: np.ndarray) -> np.ndarray:
    """∂R/∂θ_k (3, 3, 3) [k, i, j], exact by the complex step."""
    theta = np.asarray(theta, dtype=float)
    out = np.empty((3, 3, 3))
    for k in range(3):
        tc = theta.astype(complex)
        tc[k] += 1j * _H_CS
        out[k] = rotation_matrix(tc).imag / _H_CS
    return out


def _grad_trace(theta: np.ndarray, S: np.ndarray) -> np.ndarray:
    """∇_θ tr(R(θ) S) (3,)."""
    dR = rotation_derivatives(theta)
    return np.einsum("kij,ji->k", dR, S)


@dataclass
class FaceRotations:
    """The finite-rotation correction of every rigidly coupled end face.

    faces: per face (dofs (k,), components (k,), d (k, 3) = DOF location − reference point (m),
    A (3, n_q) dense rows giving the face's rotation vector θ_f = A q).
    n_full: length of the full unknown vector the dofs index into.
    """
    faces: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]
    n_full: int

    @classmethod
    def from_couplings(cls, couplings, theta_rows: Sequence[np.ndarray], n_full: int
                       ) -> "FaceRotations":
        faces = []
        for c, A in zip(couplings, theta_rows):
            A = np.asarray(A, dtype=float)
            d = np.asarray(c.coords, dtype=float) - np.asarray(c.ref_point, dtype=float)
            faces.append((np.asarray(c.dofs, dtype=np.int64),
                          np.asarray(c.components, dtype=np.int64), d, A))
        return cls(faces, n_full)

    def correction(self, q: np.ndarray) -> np.ndarray:
        """N(q) (n_full,): ((R − I − [θ]×) d)_c on the face DOFs, zero elsewhere (m)."""
        N = np.zeros(self.n_full)
        for (dofs, comp, d, A) in self.faces:
            th = A @ q
            E = rotation_matrix(th) - np.eye(3) - _skew(th)
            N[dofs] = np.einsum("ij,kj->ki", E, d)[np.arange(len(dofs)), comp]
        return N

    def jacobian_correction(self, q: np.ndarray) -> sp.csr_matrix:
        """∂N/∂q (n_full, n_q) sparse."""
        rows, cols, vals = [], [], []
        n_q = len(q)
        for (dofs, comp, d, A) in self.faces:
            th = A @ q
            dR = rotation_derivatives(th)                       # (3, 3, 3) [k, i, j]
            dE = dR - np.stack([_skew(e) for e in np.eye(3)])   # minus ∂[θ]×/∂θ_k
            # G[i, k] = ∂N_i/∂θ_k = (dE_k d_i)_{c_i}
            G = np.einsum("kab,ib->iak", dE, d)[np.arange(len(dofs)), comp]   # (ndof_f, 3)
            B = G @ A                                            # (ndof_f, n_q) dense in few cols
            nzc = np.flatnonzero(np.any(A != 0, axis=0))
            rr, cc = np.meshgrid(dofs, nzc, indexing="ij")
            rows.append(rr.ravel())
            cols.append(cc.ravel())
            vals.append(B[:, nzc].ravel())
        if not rows:
            return sp.csr_matrix((self.n_full, n_q))
        return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(self.n_full, n_q))

    def geometric_stiffness(self, q: np.ndarray, r_full: np.ndarray) -> sp.csr_matrix:
        """Σ_f A_fᵀ H_f A_f (n_q, n_q): the second derivative of the face kinematics contracted
        with the full residual force r (N)."""
        n_q = len(q)
        K = sp.csr_matrix((n_q, n_q))
        for (dofs, comp, d, A) in self.faces:
            th = A @ q
            f = np.zeros((len(dofs), 3))
            f[np.arange(len(dofs)), comp] = r_full[dofs]
            S = d.T @ f                                          # Σ d_i (r_i e_ci)ᵀ
            H = np.empty((3, 3))
            for k in range(3):
                e = np.zeros(3)
                e[k] = _H_FD
                H[:, k] = (_grad_trace(th + e, S) - _grad_trace(th - e, S)) / (2 * _H_FD)
            H = 0.5 * (H + H.T)
            nzc = np.flatnonzero(np.any(A != 0, axis=0))
            Ac = A[:, nzc]
            blk = Ac.T @ H @ Ac
            rr, cc = np.meshgrid(nzc, nzc, indexing="ij")
            K = K + sp.csr_matrix((blk.ravel(), (rr.ravel(), cc.ravel())), shape=(n_q, n_q))
        return K.tocsr()
