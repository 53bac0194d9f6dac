"""The linear solver of the grip's Newton iterations: PARDISO (``fe_core.solvers``) with
iterative refinement, and static condensation of element-local pressure unknowns."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..solvers import factorize, is_symmetric, resolve_backend


class _PressureCondensation:
    """Static condensation of element-local pressure unknowns out of a Newton system.

    ``blocks`` (n_blocks, n_p): the indices of each element's pressure unknowns; the pressure
    rows couple only to their own element (block-diagonal K_pp, negative definite) and to the
    element's displacements. The system [K_aa K_ap; K_pa K_pp] [x_a; x_p] = [b_a; b_p] is solved
    as (K_aa − K_ap K_pp⁻¹ K_pa) x_a = b_a − K_ap K_pp⁻¹ b_p, x_p = K_pp⁻¹ (b_p − K_pa x_a):
    the same Newton step, but the global factorisation sees no saddle-point pressure block.
    Why (measured on the coarse finger): with four pressures per element the factorised u–p
    tangent needed PARDISO's pivot perturbation, the steps were inexact, Newton stalled at
    |R| ~ 10⁻² N for 25 iterations and the ramp cut back for minutes at 0.5 N of grip.
    """

    def __init__(self, blocks: np.ndarray, n: int):
        self.blocks = np.asarray(blocks, dtype=np.int64)
        self.n = int(n)
        p = self.blocks.ravel()
        mask = np.ones(self.n, dtype=bool)
        mask[p] = False
        self.p = p
        self.a = np.flatnonzero(mask)

    def condense(self, K):
        """(K_aa − K_ap K_pp⁻¹ K_pa (csr), K_ap, K_pa, K_pp⁻¹)."""
        Kaa, Kap, Kpa, Kpp_inv = self.split(K)
        Kc = (Kaa - Kap @ Kpp_inv @ Kpa).tocsr()
        Kc.sum_duplicates()
        return Kc, Kap, Kpa, Kpp_inv

    def split(self, K):
        """(K_aa, K_ap, K_pa, K_pp⁻¹) with K_pp⁻¹ inverted block by block (sparse)."""
        nb, k = self.blocks.shape
        K = sp.csr_matrix(K)
        Ka, Kp = K[self.a], K[self.p]
        Kpp = Kp[:, self.p].tocoo()
        bi, bj = Kpp.row // k, Kpp.col // k
        if np.any(bi != bj):
            raise ValueError("pressure unknowns couple across elements: not condensable")
        B = np.zeros((nb, k, k))
        np.add.at(B, (bi, Kpp.row % k, Kpp.col % k), Kpp.data)
        inv = np.linalg.inv(B)
        idx = np.arange(nb * k).reshape(nb, k)
        r = np.repeat(idx, k, axis=1).ravel()
        c = np.tile(idx, (1, k)).ravel()
        Kpp_inv = sp.csr_matrix((inv.ravel(), (r, c)), shape=(nb * k, nb * k))
        return Ka[:, self.a], Ka[:, self.p], Kp[:, self.a], Kpp_inv


def make_linear_solver(backend: str = "auto", pressure_blocks: np.ndarray | None = None):
    """A ``linear_solver(K, b)`` for ``fe_core.nonlinear`` on ``fe_core.solvers.factorize``.

    PARDISO in real arithmetic (LDLᵀ when the tangent is symmetric, i.e. no slipping node; LU
    otherwise: half the time of complex factors for the same Newton iterations and grip, coarse
    ramp to ψ 0.03 rad 81 → 40 s, bench/bench_preload.py) with up to three steps of iterative
    refinement on the full system. ``pressure_blocks``
    (element-local pressure unknowns, ``_PressureCondensation``) are condensed out before the
    factorisation. A non-finite solve or one with a backward error above 1e-9 is reported as
    ``LinAlgError`` so the load step is cut back.
    """
    name = resolve_backend(backend)
    memo = {"fact": None, "n_factor": 0}

    def factor(A, perm=None):
        if perm is not None:   # fixed pattern (fe_core.reduced_assembly): Aᵀ's data is a gather
            d = A.data - A.data[perm]
            sym = d.size == 0 or np.abs(d).max() <= 1e-10 * np.abs(A.data).max()
        else:
            sym = is_symmetric(A, 1e-10)
        try:
            f = factorize(A, name, symmetric=sym if name == "pardiso" else None,
                          previous=memo["fact"], real_arithmetic=name == "pardiso")
        except Exception as exc:  # PardisoError, RuntimeError (singular SuperLU)
            memo["fact"] = None
            raise np.linalg.LinAlgError(f"factorisation failed: {exc}") from exc
        memo["fact"] = f
        memo["n_factor"] += 1
        return f

    def solve(K, b):
        perm = getattr(K, "transpose_permutation", None)
        K = sp.csr_matrix(K)
        if pressure_blocks is not None and len(pressure_blocks):
            cond = _PressureCondensation(pressure_blocks, K.shape[0])
            Kc, Kap, Kpa, Kpp_inv = cond.condense(K)
            fa = factor(Kc)

            class _F:  # the condensed factorisation as a solve of the full system
                @staticmethod
                def solve(rhs):
                    rhs = np.asarray(rhs, dtype=float)
                    ra, rp = rhs[cond.a], rhs[cond.p]
                    xa = np.real(fa.solve(ra - Kap @ (Kpp_inv @ rp)))
                    out = np.empty_like(rhs)
                    out[cond.a] = xa
                    out[cond.p] = Kpp_inv @ (rp - Kpa @ xa)
                    return out
            f = _F
        else:
            f = factor(K, perm)
        x = np.real(f.solve(b))
        # backward error ‖r‖ / (‖K‖‖x‖ + ‖b‖): before contact the finger hangs on the 0.01
        # N·m/rad joint springs, so a tiny moment gives a large rigid rotation x and the
        # round-off floor ε‖K‖‖x‖ is ~1e-5 of ‖b‖ — no solver beats that (SuperLU: 1.7e-5),
        # and Newton only needs a small backward error
        bn = np.linalg.norm(b)
        Kn = float(abs(K).sum(axis=1).max())

        def berr(x):
            r = b - K @ x
            return r, np.linalg.norm(r) / (Kn * np.linalg.norm(x) + bn + 1e-300)

        r, e = berr(x)
        for _ in range(3):
            if not np.isfinite(e) or e <= 1e-14:
                break
            x1 = x + np.real(f.solve(r))
            r1, e1 = berr(x1)
            if not e1 < 0.5 * e:
                break
            x, r, e = x1, r1, e1
        if not np.all(np.isfinite(x)) or not e <= 1e-9:
            raise np.linalg.LinAlgError(f"inaccurate linear solve (backward error {e:.2e})")
        return x

    solve.backend = name
    solve.memo = memo
    return solve
