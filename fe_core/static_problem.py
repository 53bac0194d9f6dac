"""A ready-made static problem for ``fe_core.nonlinear``'s Newton solver: element groups
(``fe_core.hyperelastic``), linear constraints and ties (``constraint_map``), optional exact
rigid face rotations, and the frictional contact of a body's nodes on the rigid cylinder
(``CylinderContact``, forces from ``fe_core.contact``), with the history hooks the load path
calls (get/set_history, augment, commit).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
import scipy.sparse as sp

from .contact import (ContactHistory, PenaltyFrictionContactParams, augment_multipliers,
                      contact_response, initial_history, max_penetration, node_contact,
                      update_history)
from .element_local import local_response
from .hyperelastic import ElementGroup, assemble_internal

__all__ = ["constraint_map", "CylinderContact", "StaticProblem"]


def constraint_map(ndof: int, fixed: Sequence[int] = (), ties: Sequence[Sequence[int]] = ()
                   ) -> tuple[sp.csr_matrix, list[int]]:
    """Selection/tie matrix T with u = T q + g: fixed DOFs get no unknown (their value comes
    from g), each tie (e.g. the y-DOFs of a rigid platen's nodes) shares one unknown, every
    other DOF has its own. Returns (T (ndof, nq), column index of each tie).
    """
    col = -np.ones(ndof, dtype=int)
    fixed = np.asarray(fixed, dtype=int)
    tied = np.concatenate([np.asarray(t, dtype=int) for t in ties]) if len(ties) else \
        np.zeros(0, dtype=int)
    if np.intersect1d(fixed, tied).size or len(np.unique(tied)) != len(tied):
        raise ValueError("a DOF is both fixed and tied, or in two ties")
    own = np.setdiff1d(np.arange(ndof), np.concatenate([fixed, tied]))
    col[own] = np.arange(len(own))
    tie_cols = []
    for k, t in enumerate(ties):
        c = len(own) + k
        col[np.asarray(t, dtype=int)] = c
        tie_cols.append(c)
    rows = np.where(col >= 0)[0]
    T = sp.csr_matrix((np.ones(len(rows)), (rows, col[rows])), shape=(ndof, len(own) + len(ties)))
    return T, tie_cols


_POOL: dict = {}


def _group_responses(groups, u, need_tangent, threads):
    """``local_response`` of every group, in group order; with ``threads`` > 1 the groups run
    on a thread pool (largest first). An ElementInversionError is raised for the first
    failing group in group order, as the sequential loop would."""
    if threads <= 1 or len(groups) < 2:
        return [local_response(g, u, need_tangent) for g in groups]
    from concurrent.futures import ThreadPoolExecutor
    ex = _POOL.get(threads)
    if ex is None:
        ex = _POOL[threads] = ThreadPoolExecutor(max_workers=threads,
                                                 thread_name_prefix="fe-assembly")
    order = sorted(range(len(groups)), key=lambda i: -groups[i].dofs.size)
    from concurrent.futures import wait
    futs = {i: ex.submit(local_response, groups[i], u, need_tangent) for i in order}
    wait(list(futs.values()))               # all done before a failure is raised
    return [futs[i].result() for i in range(len(groups))]   # re-raises the first failure


@dataclass
class CylinderContact:
    """Contact nodes of a body on the rigid cylinder, with their (mutable) history.

    X (n, 3) reference positions (m), node_dofs (n, 3) global DOFs, areas (n,) tributary
    areas (m²). ``history`` is replaced (never mutated) at augment/commit.
    """
    X: np.ndarray
    node_dofs: np.ndarray
    areas: np.ndarray
    params: PenaltyFrictionContactParams
    history: ContactHistory | None = None

    def __post_init__(self):
        if self.history is None:
            self.history = initial_history(self.X)


@dataclass
class StaticProblem:
    """Static equilibrium T^T [f_int(u) − f_c(u) − f_ext(λ)] − q_ext(λ) = 0 for u = T q + g(λ).

    groups          element groups (fe_core.hyperelastic) of the body
    T               from ``constraint_map``; the Newton unknown is q (reduced DOFs)
    u_prescribed    λ → full-length prescribed displacement g (m), nonzero on fixed DOFs only
    f_external      λ → full-length nodal external force (N), or None
    q_external      λ → generalised force on the reduced unknowns (N), e.g. a platen's load
    contact         CylinderContact or None
    rotations       ``fe_core.finite_rotation.FaceRotations`` or None: u = T q + N(q) with the
                    exact rigid motion of coupled faces (Jacobian T + ∂N/∂q, plus its
                    geometric stiffness in the tangent)
    fast_assembly   True: element matrices with closed-form tangents scattered straight onto
                    the fixed pattern of the reduced tangent (``fe_core.reduced_assembly``);
                    False: the original path (complex-step tangents, COO → CSR per group,
                    sparse Jᵀ K J), kept as the reference. Same residual to round-off (the
                    force f bit for bit), same tangent to round-off
                    (tests/fe_core/test_fast_assembly.py); residual + tangent of the default
                    finger 2.0 → 0.6 s (bench/bench_newton_profile.py).
    """
    groups: Sequence[ElementGroup]
    T: sp.csr_matrix
    u_prescribed: Callable[[float], np.ndarray] | None = None
    f_external: Callable[[float], np.ndarray] | None = None
    q_external: Callable[[float], np.ndarray] | None = None
    contact: CylinderContact | None = None
    rotations: Any = None
    last_contact_state: Any = field(default=None, repr=False)
    accepted_contact_state: Any = field(default=None, repr=False)  # at the last commit
    n_displacement: int | None = None  # leading entries of T q that are nodal displacements
                                       # (3 per node; the rest e.g. element pressures)
    fast_assembly: bool = True
    assembly_threads: int = 1         # fast path: element groups on this many threads (numpy
                                      # releases the GIL in its kernels; results summed in
                                      # group order, so the same bits as one thread). 1 by
                                      # default: on the shared 2-core machine (load 4-5) two
                                      # threads gained nothing (default finger, 0.97 vs 0.96 s)
    _assembler: Any = field(default=None, repr=False, compare=False)
    _assembler_key: Any = field(default=None, repr=False, compare=False)

    def _extra_tangents(self) -> list:
        """Fixed (n_q, n_q) matrices the fast path adds to every tangent (subclasses)."""
        return []

    def assembler(self):
        """The ``ReducedAssembler`` of this problem's groups, contact nodes, T and rotations
        (built on first use, rebuilt if one of them is replaced)."""
        from .reduced_assembly import ReducedAssembler
        c = self.contact
        key = (id(self.T), tuple(id(g) for g in self.groups), id(self.rotations),
               None if c is None else id(c.node_dofs), tuple(id(x) for x in self._extra_tangents()))
        if self._assembler is None or self._assembler_key != key:
            blocks = []
            for g in self.groups:
                if g.formulation == "mixed_up":
                    blocks.append(np.concatenate(
                        [g.dofs, g.pressure_dofs.reshape(len(g.dofs), -1)], axis=1))
                else:
                    blocks.append(g.dofs)
            if c is not None:
                blocks.append(np.asarray(c.node_dofs))
            self._assembler = ReducedAssembler(self.T, blocks, self.rotations,
                                               self._extra_tangents())
            self._assembler_key = key
        return self._assembler

    def correction_size(self, dq: np.ndarray) -> float:
        """Largest nodal displacement (m) of a correction dq of the unknowns (linear part T dq,
        which is what a Newton correction moves to first order)."""
        du = self.T @ dq
        n = len(du) if self.n_displacement is None else self.n_displacement
        return float(np.sqrt((du[:n].reshape(-1, 3) ** 2).sum(axis=1).max(initial=0.0)))

    @property
    def ndof(self) -> int:
        return self.T.shape[0]

    def full(self, q: np.ndarray, lf: float) -> np.ndarray:
        u = self.T @ q
        if self.rotations is not None:
            u = u + self.rotations.correction(q)
        return u + self.u_prescribed(lf) if self.u_prescribed is not None else u

    def reduce(self, u: np.ndarray, lf: float) -> np.ndarray:
        """q such that full(q, lf) matches u on the unconstrained DOFs (tie: mean value)."""
        g = self.u_prescribed(lf) if self.u_prescribed is not None else 0.0
        TtT = np.asarray(self.T.sum(axis=0)).ravel()
        return (self.T.T @ (u - g)) / TtT

    def _forces(self, q, lf, need_tangent):
        if self.fast_assembly:
            return self._forces_fast(q, lf, need_tangent)
        return self._forces_reference(q, lf, need_tangent)

    def _forces_fast(self, q, lf, need_tangent):
        """``_forces_reference`` on the fixed-pattern path (``fast_assembly``)."""
        u = self.full(q, lf)
        f = np.zeros(len(u))
        K_loc = []
        for r in _group_responses(self.groups, u, need_tangent, self.assembly_threads):
            f += r.force                        # the same force sums as assemble_internal
            K_loc.append(r.K_local)
        scale = [np.linalg.norm(f)]
        if self.f_external is not None:
            fe = self.f_external(lf)
            scale.append(np.linalg.norm(fe))
            f = f - fe
        if self.contact is not None:
            c = self.contact
            state, Kb = node_contact(c.X + u[c.node_dofs], c.areas, c.params, c.history)
            fc = np.bincount(c.node_dofs.ravel(), weights=state.force.ravel(), minlength=len(u))
            self.last_contact_state = state
            scale.append(np.linalg.norm(fc))
            f = f - fc
            K_loc.append(Kb)
        self.last_full_residual = f
        asm = self.assembler()
        Jc = asm.jacobian_coupled(q)
        R = asm.reduce_vector(f, Jc)
        if self.q_external is not None:
            qe = self.q_external(lf)
            scale.append(np.linalg.norm(qe))
            R = R - qe
        self._scale = float(max(scale))
        if not need_tangent:
            return R, None
        G = None if self.rotations is None else self.rotations.geometric_stiffness(q, f)
        return R, asm.tangent(K_loc, Jc, G)

    def _forces_reference(self, q, lf, need_tangent):
        u = self.full(q, lf)
        _, f, K = assemble_internal(self.groups, u, need_tangent)
        scale = [np.linalg.norm(f)]     # includes the reactions on constrained DOFs
        if self.f_external is not None:
            fe = self.f_external(lf)
            scale.append(np.linalg.norm(fe))
            f = f - fe
        if self.contact is not None:
            c = self.contact
            fc, Kc, state = contact_response(u, c.X, c.node_dofs, c.areas, c.params, c.history,
                                             need_tangent)
            self.last_contact_state = state
            scale.append(np.linalg.norm(fc))
            f = f - fc
            if need_tangent:
                K = K + Kc
        self.last_full_residual = f
        Jk = self.jacobian(q)
        R = Jk.T @ f
        if self.q_external is not None:
            qe = self.q_external(lf)
            scale.append(np.linalg.norm(qe))
            R = R - qe
        self._scale = float(max(scale))
        if not need_tangent:
            return R, None
        Kq = Jk.T @ K @ Jk
        if self.rotations is not None:
            Kq = Kq + self.rotations.geometric_stiffness(q, f)
        return R, Kq.tocsr()

    def jacobian(self, q: np.ndarray) -> sp.csr_matrix:
        """∂u/∂q at q: T, plus the finite-rotation term when ``rotations`` is set."""
        if self.rotations is None:
            return self.T
        return (self.T + self.rotations.jacobian_correction(q)).tocsr()

    def residual(self, q, lf):
        return self._forces(q, lf, False)[0]

    def force_scale(self, q, lf) -> float:
        """Largest of |f_int| (with reactions), |f_ext|, |f_c|, |q_ext| at q (N)."""
        self._forces(q, lf, False)
        return self._scale

    def tangent(self, q, lf):
        return self._forces(q, lf, True)[1]

    def residual_and_tangent(self, q, lf):
        return self._forces(q, lf, True)

    def contact_state(self, q, lf):
        """ContactState at q with the *current* history. After ``commit`` that history has
        λ ← t_N and moved stick points, so use ``accepted_contact_state`` for the equilibrium
        forces of the last accepted step."""
        c = self.contact
        u = self.full(q, lf)
        return contact_response(u, c.X, c.node_dofs, c.areas, c.params, c.history, False)[2]

    # history hooks used by solve_load_path
    def get_history(self):
        return None if self.contact is None else self.contact.history

    def set_history(self, h):
        if self.contact is not None:
            self.contact.history = h

    def augment(self, q, lf) -> bool:
        """AL pass: True (and λ ← t_N) while some contact node penetrates beyond tolerance."""
        if self.contact is None or self.contact.params.onset_m > 0:   # compliant layer: no AL
            return False
        st = self.contact_state(q, lf)
        if max_penetration(st) <= self.contact.params.penetration_tol_m:
            return False
        self.contact.history = augment_multipliers(st, self.contact.history)
        return True

    def commit(self, q, lf):
        if self.contact is None:
            return
        c = self.contact
        st = self.contact_state(q, lf)
        self.accepted_contact_state = st
        x = c.X + self.full(q, lf)[c.node_dofs]
        c.history = update_history(x, st, c.areas, c.params, c.history)
