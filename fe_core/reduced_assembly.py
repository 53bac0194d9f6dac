"""Assembly of the reduced tangent Jᵀ K J straight from element matrices onto a fixed pattern.

``fe_core.static_problem.StaticProblem`` solves for reduced unknowns q with u = T q + N(q)
(N: the exact rigid motion of coupled end faces, ``fe_core.finite_rotation``), so its tangent is
K_q = Jᵀ K J + (rotation geometric stiffness) + (fixed extra matrices), J = T + ∂N/∂q. The plain
way (``StaticProblem.fast_assembly = False``) assembles each group's K by COO → CSR, sums the
groups and the contact, and forms Jᵀ K J with two sparse products every Newton iteration; on the
default finger that was ~0.6 s of sparse bookkeeping per tangent besides the element kernels
(``bench/bench_newton_profile.py``). Here everything that does not depend on the state is done
once:

- every full DOF is *plain* (its row of J is one entry 1.0 that the rotations never touch and
  no other DOF shares: the free FE DOFs and the element pressures) or *coupled* (an end-face
  DOF, its row of J dense in the few joint coordinates ``jcols``; also tied DOFs) or *empty*
  (no unknown: a prescribed DOF);
- each local entry (a, b) of each element/contact block with both DOFs plain lands in one
  entry of K_q: its position in K_q's CSR data is precomputed, and K_q.data is one
  ``np.bincount`` over all local entries (entries of other kinds go to a dummy slot);
- entries touching a coupled DOF are collected the same way into three small fixed-pattern
  matrices X_pc, X_cp, X_cc (plain × coupled, coupled × plain, coupled × coupled) and reduced
  with the dense J_c (n_c × n_jcols): K_q[p, jcols] += X_pc J_c, K_q[jcols, p] += J_cᵀ X_cp,
  K_q[jcols, jcols] += J_cᵀ X_cc J_c;
- the pattern of K_q is fixed (structurally symmetric, explicit zeros kept), so PARDISO can
  always reuse its symbolic analysis and the symmetry test is one gather
  (``transpose_permutation``).

The result equals the plain path's K_q to round-off (the same sums in another order; tested in
tests/fe_core/test_fast_assembly.py) and the residual Jᵀ f likewise (T and J_c applied
separately); the force f itself is bit for bit the same.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import scipy.sparse as sp

__all__ = ["ReducedAssembler", "transpose_permutation"]


def _keys(rows, cols, n):
    return np.asarray(rows, dtype=np.int64) * n + np.asarray(cols, dtype=np.int64)


def transpose_permutation(indptr: np.ndarray, indices: np.ndarray, n: int) -> np.ndarray | None:
    """For a canonical CSR pattern: perm with (Aᵀ).data = A.data[perm], or None when the
    pattern is not structurally symmetric."""
    rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(indptr))
    cols = np.asarray(indices, dtype=np.int64)
    k = rows * n + cols
    kt = cols * n + rows                      # key of the transposed entry
    pos = np.searchsorted(k, kt)
    if np.any(pos >= k.size) or np.any(k[np.minimum(pos, k.size - 1)] != kt):
        return None
    return pos


class _Sub:
    """A fixed-pattern sparse matrix filled by one bincount over selected local entries."""

    def __init__(self, rows, cols, shape):
        keys = np.unique(_keys(rows, cols, shape[1]))
        self.shape = shape
        r, c = np.divmod(keys, shape[1])
        self.keys = keys
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(r, minlength=shape[0]))])
        self.indices = c.astype(np.int32)

    def positions(self, rows, cols):
        return np.searchsorted(self.keys, _keys(rows, cols, self.shape[1]))

    def matrix(self, data):
        return sp.csr_matrix((data, self.indices, self.indptr), shape=self.shape)


class ReducedAssembler:
    """Fixed-pattern assembly of K_q = Jᵀ (Σ blocks) J + extras (module docstring).

    T: (n_full, n_q) the linear reduction; ``rotations``: ``FaceRotations`` or None;
    ``block_dofs``: the (E, m) global DOFs of each block of local matrices, in the order they
    are passed to ``tangent`` (element groups, then e.g. the contact nodes' (n, 3));
    ``extras``: fixed (n_q, n_q) matrices added to every tangent (e.g. lumped springs).
    """

    def __init__(self, T, block_dofs: Sequence[np.ndarray], rotations=None,
                 extras: Sequence = ()):
        T = sp.csr_matrix(T, copy=True)
        T.sum_duplicates()
        n_full, n_q = T.shape
        self.n_full, self.n_q = n_full, n_q
        self.T = T
        self.Tt = T.T.tocsr()
        self.rotations = rotations
        cnt = np.diff(T.indptr)
        first = np.minimum(T.indptr[:-1], max(T.nnz - 1, 0))
        face = np.zeros(n_full, dtype=bool)
        faces = [] if rotations is None else list(rotations.faces)
        for (dofs, _, _, _) in faces:
            face[dofs] = True
        plain = (cnt == 1) & ~face
        plain &= T.data[first] == 1.0
        # a tie (several DOFs on one unknown, ``constraint_map``) is reduced like a coupled row
        col_of = np.where(plain, T.indices[first], -1)
        shared = np.bincount(col_of[plain], minlength=n_q) > 1
        plain &= ~shared[np.maximum(col_of, 0)]
        qcol = np.full(n_full, -1, dtype=np.int64)
        qcol[plain] = T.indices[first[plain]]
        coupled = ~plain & ((cnt > 0) | face)
        crow = np.flatnonzero(coupled)
        cidx = np.full(n_full, -1, dtype=np.int64)
        cidx[crow] = np.arange(crow.size)
        Tc = T[crow]
        cols = [Tc.indices.astype(np.int64)]
        for (dofs, _, _, A) in faces:
            cols.append(np.flatnonzero(np.any(np.asarray(A) != 0, axis=0)))
        jcols = np.unique(np.concatenate(cols)) if crow.size else np.zeros(0, np.int64)
        self.qcol, self.cidx, self.crow, self.jcols = qcol, cidx, crow, jcols
        n_c, n_j = crow.size, jcols.size
        self.Tc_dense = Tc[:, jcols].toarray() if n_c else np.zeros((0, 0))
        jidx = np.full(n_q, -1, dtype=np.int64)
        jidx[jcols] = np.arange(n_j)
        self.jidx = jidx
        # structural pattern of J_c (n_c × n_j): T's entries and each face's rotation columns
        js_r = [np.repeat(np.arange(n_c), np.diff(Tc.indptr))]
        js_c = [jidx[Tc.indices]]
        self._face_rows = []
        for (dofs, comp, d, A) in faces:
            nzc = jidx[np.flatnonzero(np.any(np.asarray(A) != 0, axis=0))]
            rr = cidx[np.asarray(dofs)]
            js_r.append(np.repeat(rr, nzc.size))
            js_c.append(np.tile(nzc, rr.size))
            self._face_rows.append(rr)
        Js = sp.csr_matrix((np.ones(sum(map(len, js_r))), (np.concatenate(js_r),
                                                              np.concatenate(js_c))),
                           shape=(n_c, n_j))
        Js.data[:] = 1.0
        self._Js = Js
        self._block_dofs = [np.asarray(d, dtype=np.int64) for d in block_dofs]
        self._extras_in = list(extras)
        self._built = False

    def _build_pattern(self):
        """The fixed pattern of K_q and every local entry's destination (once, at the first
        tangent: a residual-only use needs none of it)."""
        qcol, cidx, jcols = self.qcol, self.cidx, self.jcols
        n_q, n_c, n_j, Js = self.n_q, self.crow.size, self.jcols.size, self._Js
        block_dofs, extras = self._block_dofs, self._extras_in
        # classify every local entry of every block
        pp_r, pp_c, pc_r, pc_c, cp_r, cp_c, cc_r, cc_c = ([] for _ in range(8))
        self._blocks = []
        for dofs in block_dofs:
            dofs = np.asarray(dofs, dtype=np.int64)
            E, m = dofs.shape
            r = np.broadcast_to(dofs[:, :, None], (E, m, m)).ravel()
            c = np.broadcast_to(dofs[:, None, :], (E, m, m)).ravel()
            qr, qc, kr, kc = qcol[r], qcol[c], cidx[r], cidx[c]
            kind = np.full(r.size, -1, dtype=np.int8)
            kind[(qr >= 0) & (qc >= 0)] = 0
            kind[(qr >= 0) & (kc >= 0)] = 1
            kind[(kr >= 0) & (qc >= 0)] = 2
            kind[(kr >= 0) & (kc >= 0)] = 3
            self._blocks.append((dofs.shape, kind))
            for k, (lr, lc, a, b) in enumerate([(pp_r, pp_c, qr, qc), (pc_r, pc_c, r, kc),
                                                (cp_r, cp_c, kr, c), (cc_r, cc_c, kr, kc)]):
                s = kind == k
                lr.append(a[s])
                lc.append(b[s])
        cat = (lambda x: np.concatenate(x) if x else np.zeros(0, np.int64))
        pp_r, pp_c, pc_r, pc_c = cat(pp_r), cat(pp_c), cat(pc_r), cat(pc_c)
        cp_r, cp_c, cc_r, cc_c = cat(cp_r), cat(cp_c), cat(cc_r), cat(cc_c)
        # plain rows/cols adjacent to coupled DOFs, numbered compactly
        pa = np.unique(pc_r)
        pb = np.unique(cp_c)
        self.pa, self.pb = pa, pb
        self.Xpc = _Sub(np.searchsorted(pa, pc_r), pc_c, (pa.size, n_c))
        self.Xcp = _Sub(cp_r, np.searchsorted(pb, cp_c), (n_c, pb.size))
        self.Xcc = _Sub(cc_r, cc_c, (n_c, n_c))
        # structural pattern of the coupled contributions in K_q
        Spc = self.Xpc.matrix(np.ones(self.Xpc.keys.size))
        Scp = self.Xcp.matrix(np.ones(self.Xcp.keys.size))
        Y = (Spc @ Js).tocoo()                               # (n_pa, n_j)
        Y2 = (Scp.T @ Js).tocoo()                            # (n_pb, n_j): transposed
        self._y = (Y.row, Y.col)
        self._y2 = (Y2.row, Y2.col)
        rows = [pp_r, qcol[pa[Y.row]], jcols[Y2.col]]
        cols = [pp_c, jcols[Y.col], qcol[pb[Y2.row]]]
        zr, zc = np.meshgrid(np.arange(n_j), np.arange(n_j), indexing="ij")
        rows.append(jcols[zr.ravel()])
        cols.append(jcols[zc.ravel()])
        for X in extras:
            X = sp.coo_matrix(X)
            rows.append(X.row)
            cols.append(X.col)
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        keys = np.unique(np.concatenate([_keys(rows, cols, n_q), _keys(cols, rows, n_q)]))
        r, c = np.divmod(keys, n_q)
        self.keys = keys
        self.nnz = keys.size
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(r, minlength=n_q))]
                                     ).astype(np.int32)
        self.indices = c.astype(np.int32)
        pos = (lambda a, b: np.searchsorted(keys, _keys(a, b, n_q)))
        # one position per local entry: K_q data for plain–plain, a dummy slot (nnz) otherwise
        off = 0
        pos_pp_all = pos(pp_r, pp_c)
        pos_pc, pos_cp, pos_cc = (self.Xpc.positions(np.searchsorted(pa, pc_r), pc_c),
                                  self.Xcp.positions(cp_r, np.searchsorted(pb, cp_c)),
                                  self.Xcc.positions(cc_r, cc_c))
        cursor = {0: 0, 1: 0, 2: 0, 3: 0}
        pos_pp_blocks, sel_blocks = [], {1: [], 2: [], 3: []}
        for (shape, kind) in self._blocks:
            p = np.full(kind.size, self.nnz, dtype=np.int64)
            s = kind == 0
            n0 = int(s.sum())
            p[s] = pos_pp_all[cursor[0]:cursor[0] + n0]
            cursor[0] += n0
            pos_pp_blocks.append(p)
            for k, allpos in ((1, pos_pc), (2, pos_cp), (3, pos_cc)):
                sk = np.flatnonzero(kind == k)
                sel_blocks[k].append((sk + off, allpos[cursor[k]:cursor[k] + sk.size]))
                cursor[k] += sk.size
            off += kind.size
        self._pos_pp = np.concatenate(pos_pp_blocks) if pos_pp_blocks else np.zeros(0, np.int64)
        self._sel = {k: (np.concatenate([a for a, _ in v]) if v else np.zeros(0, np.int64),
                         np.concatenate([b for _, b in v]) if v else np.zeros(0, np.int64))
                     for k, v in sel_blocks.items()}
        self._n_local = off
        self._pos_y = pos(qcol[pa[Y.row]], jcols[Y.col])
        self._pos_y2 = pos(jcols[Y2.col], qcol[pb[Y2.row]])
        self._pos_z = pos(jcols[zr.ravel()], jcols[zc.ravel()]).reshape(n_j, n_j)
        self._extra = []
        for X in extras:
            X = sp.coo_matrix(X)
            self._extra.append((pos(X.row, X.col), X.data.astype(float)))
        self.perm_T = transpose_permutation(self.indptr, self.indices, n_q)
        del self._blocks
        self._built = True

    # ------------------------------------------------------------------------------------------
    def jacobian_coupled(self, q: np.ndarray) -> np.ndarray:
        """J_c (n_c, n_jcols): the coupled rows of J = T + ∂N/∂q at q, dense (the same values
        as ``FaceRotations.jacobian_correction`` added to T)."""
        Jc = self.Tc_dense.copy()
        if self.rotations is None or not len(self.crow):
            return Jc
        from .finite_rotation import _skew, rotation_derivatives
        basis = np.stack([_skew(e) for e in np.eye(3)])
        for (dofs, comp, d, A), rr in zip(self.rotations.faces, self._face_rows):
            th = A @ q
            dE = rotation_derivatives(th) - basis
            G = np.einsum("kab,ib->iak", dE, d)[np.arange(len(dofs)), comp]   # (ndof_f, 3)
            Jc[rr] += G @ A[:, self.jcols]
        return Jc

    def reduce_vector(self, f: np.ndarray, Jc: np.ndarray) -> np.ndarray:
        """Jᵀ f for a full-length f: Tᵀ f plus the rotation part on the joint coordinates."""
        R = self.Tt @ f
        if len(self.crow):
            R[self.jcols] += (Jc - self.Tc_dense).T @ f[self.crow]
        return R

    def tangent(self, K_blocks: Sequence[np.ndarray], Jc: np.ndarray,
                extra: sp.spmatrix | None = None) -> sp.csr_matrix:
        """K_q (canonical CSR on the fixed pattern) from the blocks' local matrices (each
        (E, m, m), in ``block_dofs`` order), J_c at the state and an optional state-dependent
        sparse (n_q, n_q) term on the joint coordinates (the rotation geometric stiffness)."""
        if not self._built:
            self._build_pattern()
        flat = np.concatenate([np.asarray(K, dtype=float).reshape(-1) for K in K_blocks])
        if flat.size != self._n_local:
            raise ValueError("local matrices do not match the blocks of this assembler")
        data = np.bincount(self._pos_pp, weights=flat, minlength=self.nnz + 1)[:self.nnz]
        if len(self.crow):
            subs = {}
            for k, S in ((1, self.Xpc), (2, self.Xcp), (3, self.Xcc)):
                sel, pos = self._sel[k]
                subs[k] = S.matrix(np.bincount(pos, weights=flat[sel], minlength=S.keys.size))
            Y = subs[1] @ Jc                          # (n_pa, n_j)
            Y2 = subs[2].T @ Jc                       # (n_pb, n_j) = (J_cᵀ X_cp)ᵀ
            Z = Jc.T @ (subs[3] @ Jc)                 # (n_j, n_j)
            data[self._pos_y] += Y[self._y]
            data[self._pos_y2] += Y2[self._y2]
            data[self._pos_z.ravel()] += Z.ravel()
        for pos, vals in self._extra:
            np.add.at(data, pos, vals)
        if extra is not None:
            X = sp.coo_matrix(extra)
            ji, jj = self.jidx[X.row], self.jidx[X.col]
            if np.any(ji < 0) or np.any(jj < 0):
                raise ValueError("the extra term has entries outside the joint coordinates")
            np.add.at(data, self._pos_z[ji, jj], X.data)
        K = sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n_q, self.n_q))
        K.has_sorted_indices = True
        K.has_canonical_format = True
        K.transpose_permutation = self.perm_T   # for the symmetry test (linear_solver)
        K.pattern_owner = self                  # the same object ⇔ the same pattern
        return K
