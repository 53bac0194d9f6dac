"""Finite rotations of the coupled end faces (fe_core.finite_rotation)."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fe_core.finite_rotation import FaceRotations, rotation_derivatives, rotation_matrix
from fe_core.joints import RigidCoupling, rigid_coupling_transform


@pytest.mark.parametrize("theta", [[0.0, 0.0, 0.0], [1e-5, -2e-5, 3e-6], [0.3, -0.2, 0.5],
                                   [0.0, 0.0, 2.5]])
def test_rodrigues_matches_scipy(theta):
    R = rotation_matrix(np.array(theta))
    np.testing.assert_allclose(R, Rotation.from_rotvec(theta).as_matrix(), rtol=0, atol=1e-14)


def test_rotation_derivatives_against_central_differences():
    th = np.array([0.2, -0.4, 0.1])
    dR = rotation_derivatives(th)
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        fd = (rotation_matrix(th + e) - rotation_matrix(th - e)) / (2 * h)
        np.testing.assert_allclose(dR[k], fd, rtol=0, atol=1e-9)


def _one_face(rng, n_nodes=6):
    """A face of n nodes (all 3 components slaved) on reference point 0 of a 2-point model."""
    X = rng.normal(size=(n_nodes, 3)) * 0.01
    ref = np.array([0.001, -0.002, 0.0])
    dofs = np.arange(3 * n_nodes)
    c = RigidCoupling("f", dofs, np.tile([0, 1, 2], n_nodes), np.repeat(X, 3, axis=0), ref)
    n_dof = 3 * n_nodes + 3           # three free DOFs beside the face
    T, free = rigid_coupling_transform(n_dof, [c])
    A = np.zeros((3, T.shape[1]))
    A[:, free.size + 3:free.size + 6] = np.eye(3)     # θ of the reference point
    return X, ref, c, T, FaceRotations.from_couplings([c], [A], n_dof), free


def test_faces_move_rigidly_at_finite_rotation():
    """x + T q + N(q) keeps every distance of the face (the linear map alone stretches it)."""
    rng = np.random.default_rng(0)
    X, ref, c, T, rot, free = _one_face(rng)
    q = np.zeros(T.shape[1])
    q[free.size:free.size + 3] = [1e-3, 2e-3, -1e-3]
    q[free.size + 3:] = [0.25, -0.3, 0.4]
    u = T @ q + rot.correction(q)
    x = X + u[:X.size].reshape(-1, 3)
    d0 = np.linalg.norm(X[:, None] - X[None], axis=2)
    d1 = np.linalg.norm(x[:, None] - x[None], axis=2)
    np.testing.assert_allclose(d1, d0, rtol=0, atol=1e-15)
    xl = X + (T @ q)[:X.size].reshape(-1, 3)
    assert np.abs(np.linalg.norm(xl[:, None] - xl[None], axis=2) - d0).max() > 1e-4


def test_correction_jacobian_and_geometric_stiffness_against_differences():
    rng = np.random.default_rng(1)
    X, ref, c, T, rot, free = _one_face(rng)
    q = rng.normal(size=T.shape[1]) * 0.2
    r = rng.normal(size=T.shape[0])            # a fixed residual force vector
    J = rot.jacobian_correction(q).toarray()
    h = 1e-6
    fd = np.column_stack([(rot.correction(q + h * e) - rot.correction(q - h * e)) / (2 * h)
                          for e in np.eye(q.size)])
    np.testing.assert_allclose(J, fd, rtol=0, atol=1e-9)
    # d/dq (J(q)ᵀ r) = geometric stiffness
    G = rot.geometric_stiffness(q, r).toarray()
    fd2 = np.column_stack([(rot.jacobian_correction(q + h * e).T @ r
                            - rot.jacobian_correction(q - h * e).T @ r) / (2 * h)
                           for e in np.eye(q.size)])
    np.testing.assert_allclose(G, fd2, rtol=0, atol=1e-7 * np.abs(G).max())
    np.testing.assert_allclose(G, G.T, rtol=0, atol=1e-12 * np.abs(G).max())


def test_correction_vanishes_to_second_order_at_zero():
    rng = np.random.default_rng(2)
    X, ref, c, T, rot, free = _one_face(rng)
    assert np.abs(rot.correction(np.zeros(T.shape[1]))).max() == 0.0
    assert np.abs(rot.jacobian_correction(np.zeros(T.shape[1])).toarray()).max() < 1e-15
