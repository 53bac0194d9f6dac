"""Direct sparse solves of complex systems Z u = F with many right-hand sides.

``factorize(A, backend)`` returns an object with ``.solve(B)`` and ``.backend`` (its name, to be
reported with results). Backends:

- ``'pardiso'``: Intel MKL PARDISO called directly through ctypes (the ``mkl_rt`` library that
  pypardiso finds and loads) in complex arithmetic: matrix type 6 (complex symmetric, only the
  upper triangle is factorised) when A = Aᵀ — the case of K(ω) + iωC − ω²M with symmetric
  parts — else type 13 (complex unsymmetric). pypardiso itself only handles real matrices.
- ``'pardiso-block'``: pypardiso on the real 2n × 2n block form [[Re, −Im], [Im, Re]]; kept
  as a cross-check and fallback (measured slower, see ``bench/bench_harmonic.py``).
- ``'superlu'``: SciPy's SuperLU (always available, much slower on 3-D FE matrices).
- ``'auto'``: ``'pardiso'`` if MKL loads, else ``'superlu'``.

For a frequency sweep, pass the previous factorisation as ``previous=``: when the sparsity
pattern is unchanged, PARDISO reuses its symbolic analysis (fill-reducing ordering) and only
refactorises numerically. ``common_pattern`` puts several matrices on one pattern so that
Z(ω) can be formed as a linear combination of data arrays with a fixed structure.
"""
from __future__ import annotations

import ctypes
from typing import Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

BACKENDS = ("auto", "pardiso", "pardiso-block", "superlu")


# ----------------------------------------------------------------------------------------------
# Sparsity patterns
# ----------------------------------------------------------------------------------------------

def _canonical_csr(A) -> sp.csr_matrix:
    A = sp.csr_matrix(A)
    A.sum_duplicates()  # also sorts indices
    return A


def _keys(A: sp.csr_matrix) -> np.ndarray:
    """Row-major linear index row·n + col of each stored entry (int64: n² > 2³¹ for n > 46k)."""
    rows = np.repeat(np.arange(A.shape[0], dtype=np.int64), np.diff(A.indptr))
    return rows * A.shape[1] + A.indices.astype(np.int64)


def common_pattern(mats: Sequence) -> tuple[sp.csr_matrix, list[np.ndarray]]:
    """Union sparsity pattern of ``mats`` and each matrix's data array on it.

    Returns ``(P, data)`` with ``P`` a CSR matrix of ones on the union pattern (canonical:
    sorted, no duplicates) and ``data[k]`` such that
    ``csr_matrix((data[k], P.indices, P.indptr))`` equals ``mats[k]``. Entries absent from a
    matrix are stored as explicit zeros, so sums keep one fixed structure (what PARDISO's
    analysis reuse needs; SciPy's own ``+`` may drop zeros).
    """
    mats = [_canonical_csr(A) for A in mats]
    shape = mats[0].shape
    for A in mats:
        if A.shape != shape:
            raise ValueError(f"shape mismatch {A.shape} vs {shape}")
    ones = [sp.csr_matrix((np.ones(A.nnz), A.indices, A.indptr), shape=shape) for A in mats]
    P = _canonical_csr(sum(ones[1:], ones[0]))
    P.data[:] = 1.0
    kP = _keys(P)
    data = []
    for A in mats:
        idx = np.searchsorted(kP, _keys(A))
        d = np.zeros(P.nnz, dtype=A.dtype)
        d[idx] = A.data
        data.append(d)
    return P, data


def on_pattern(A, P: sp.csr_matrix) -> np.ndarray:
    """Data array of ``A`` on the (larger) canonical pattern ``P``; raises if A has entries outside."""
    A = _canonical_csr(A)
    kP, kA = _keys(P), _keys(A)
    idx = np.searchsorted(kP, kA)
    if np.any(idx >= kP.size) or np.any(kP[np.minimum(idx, kP.size - 1)] != kA):
        raise ValueError("matrix has entries outside the given pattern")
    d = np.zeros(P.nnz, dtype=A.dtype)
    d[idx] = A.data
    return d


def is_symmetric(A, rtol: float = 1e-12) -> bool:
    """A = Aᵀ (not the Hermitian transpose) up to rtol · max|A|."""
    A = sp.csr_matrix(A)
    D = A - A.T
    scale = np.abs(A.data).max() if A.nnz else 0.0
    return D.nnz == 0 or np.abs(D.data).max() <= rtol * scale


# ----------------------------------------------------------------------------------------------
# MKL PARDISO through ctypes (complex)
# ----------------------------------------------------------------------------------------------

_MKL = None


def _mkl_rt_near_prefix():
    """mkl_rt in ``<sys.prefix>/lib`` or the user base's ``lib`` (where the ``mkl`` wheel
    puts it), or None; ``PYPARDISO_MKL_RT`` first, as pypardiso honours it."""
    import glob
    import os
    import site
    import sys
    env = os.environ.get("PYPARDISO_MKL_RT")
    if env:
        return ctypes.CDLL(env)
    for base in (sys.prefix, site.USER_BASE):
        for path in sorted(glob.glob(os.path.join(base, "lib", "*mkl_rt*")), key=len):
            try:
                return ctypes.CDLL(path)
            except OSError:
                pass
    return None


def _mkl_pardiso():
    """The ``pardiso`` entry point of mkl_rt, or None without the ``fast`` extra (pypardiso).

    The library is looked up in the environment's ``lib`` first and only then the way
    pypardiso does: its ``PyPardisoSolver()`` globs ``<sys.prefix>/lib*/**`` recursively,
    every site-package, which took 3.8 s CPU per process (``fingervib sweep --preset coarse``
    profile; each solver worker process paid it again)."""
    global _MKL
    if _MKL is None:
        import importlib.util
        try:
            if importlib.util.find_spec("pypardiso") is None:
                raise ImportError("no pypardiso")
            lib = _mkl_rt_near_prefix()
            if lib is None:
                from pypardiso.pardiso_wrapper import PyPardisoSolver
                lib = PyPardisoSolver().libmkl
            fn = lib.pardiso
        except Exception:  # ImportError, OSError: no pypardiso or no mkl_rt
            _MKL = False
            return None
        fn.restype = None
        fn.argtypes = [ctypes.c_void_p] * 16
        _MKL = fn
    return _MKL or None


def pardiso_available() -> bool:
    return _mkl_pardiso() is not None


def _i32(v: int):
    return ctypes.byref(ctypes.c_int32(v))


class PardisoError(RuntimeError):
    pass


class _PardisoHandle:
    """Owns one PARDISO internal memory handle ``pt``; released on ``free`` / garbage collection."""

    def __init__(self, mtype: int):
        self.pt = np.zeros(64, dtype=np.int64)
        self.mtype = mtype
        self.iparm = np.zeros(64, dtype=np.int32)
        ip = self.iparm  # 0-based indices as in MKL's C documentation
        ip[0] = 1  # user-supplied iparm
        ip[1] = 2  # METIS nested-dissection ordering
        ip[7] = 0  # automatic: two refinement steps if pivots were perturbed
        ip[9] = 8 if mtype in (6, -2) else 13  # pivot perturbation 1e-8 / 1e-13
        # scaling + weighted matching: MKL's recommendation for (complex) symmetric indefinite
        # matrices, which K + iωC − ω²M is above the first resonance; default for unsymmetric.
        ip[10] = 1
        ip[12] = 1
        ip[17] = -1  # report nnz(L+U)
        ip[20] = 1  # Bunch–Kaufman pivoting (symmetric indefinite)
        ip[34] = 1  # zero-based indices: no index copies
        self.n = 0
        self.indptr = None
        self.indices = None
        self.data = None
        self.alive = False

    def call(self, phase: int, b: np.ndarray | None = None, nrhs: int = 1) -> np.ndarray | None:
        fn = _mkl_pardiso()
        err = ctypes.c_int32(0)
        x = None
        if b is not None:
            x = np.zeros_like(b)
            bp, xp = b.ctypes.data, x.ctypes.data
        else:
            dummy = np.zeros(2, dtype=complex)
            bp = xp = dummy.ctypes.data
        perm = np.zeros(1, dtype=np.int32)
        if self.data is not None:
            ap, iap, jap = self.data.ctypes.data, self.indptr.ctypes.data, self.indices.ctypes.data
        else:
            z = np.zeros(2, dtype=np.int32)
            ap = iap = jap = z.ctypes.data
        fn(self.pt.ctypes.data, _i32(1), _i32(1), _i32(self.mtype), _i32(phase), _i32(self.n),
           ap, iap, jap, perm.ctypes.data, _i32(nrhs), self.iparm.ctypes.data, _i32(0), bp, xp,
           ctypes.byref(err))
        if err.value != 0:
            raise PardisoError(f"PARDISO phase {phase} failed with error {err.value}")
        return x

    def free(self):
        if self.alive and _mkl_pardiso() is not None:
            try:
                self.call(-1)
            finally:
                self.alive = False

    def __del__(self):
        try:
            self.free()
        except Exception:
            pass


def _pardiso_operand(A, symmetric: bool, dtype=np.complex128) -> sp.csr_matrix:
    """CSR operand for PARDISO: ``dtype`` (complex128, or float64 for the real matrix types),
    sorted, the upper triangle (with every diagonal entry stored, zero or not, as PARDISO
    requires) when symmetric."""
    A = _canonical_csr(A).astype(dtype)
    if not symmetric:
        return A
    U = sp.triu(A, format="coo")
    n = A.shape[0]
    # explicit zero diagonal entries survive COO → CSR (duplicates are summed, zeros kept)
    U = sp.coo_matrix((np.concatenate([U.data, np.zeros(n, dtype)]),
                       (np.concatenate([U.row, np.arange(n)]), np.concatenate([U.col, np.arange(n)]))),
                      shape=A.shape).tocsr()
    U.sum_duplicates()
    return U


class PardisoFactorization:
    """LU/LDLᵀ factors of a sparse matrix held by MKL PARDISO: complex arithmetic (matrix types
    6 / 13), or with ``real_arithmetic`` real (−2 symmetric indefinite / 11 unsymmetric) for a
    real matrix. Why the real types: the static preload's tangent is real, and factoring it as
    complex costs ~4× the flops (measured on the coarse preload: PARDISO was 60 % of the ramp's
    time)."""

    backend = "pardiso"

    def __init__(self, A, symmetric: bool | None = None, previous: "PardisoFactorization | None" = None,
                 real_arithmetic: bool = False):
        if _mkl_pardiso() is None:
            raise ImportError("MKL PARDISO (mkl_rt via pypardiso) is not available")
        if symmetric is None:
            symmetric = is_symmetric(A)
        self.symmetric = bool(symmetric)
        if real_arithmetic and np.iscomplexobj(A.data) and np.any(A.data.imag):
            raise ValueError("real_arithmetic needs a real matrix; this one has imaginary parts")
        self.real = bool(real_arithmetic)
        U = _pardiso_operand(A, self.symmetric, np.float64 if self.real else np.complex128)
        mtype = ((-2 if self.symmetric else 11) if self.real
                 else (6 if self.symmetric else 13))
        reuse = (previous is not None and isinstance(previous, PardisoFactorization)
                 and previous._h is not None and previous._h.alive and previous._h.mtype == mtype
                 and previous._h.n == U.shape[0]
                 and np.array_equal(previous._h.indptr, U.indptr)
                 and np.array_equal(previous._h.indices, U.indices))
        if reuse:
            h = previous._h  # take over the handle: same pattern, keep the symbolic analysis
            previous._h = None
        else:
            h = _PardisoHandle(mtype)
            h.n = U.shape[0]
            h.indptr = U.indptr.astype(np.int32)
            h.indices = U.indices.astype(np.int32)
        h.data = np.ascontiguousarray(U.data)
        if reuse:
            h.call(22)  # numerical factorisation only
        else:
            h.alive = True
            h.call(12)  # analysis + numerical factorisation
        self._h = h
        self.n = U.shape[0]
        self.reused_analysis = reuse
        self.nnz_factors = int(h.iparm[17])

    def solve(self, B) -> np.ndarray:
        if self._h is None or not self._h.alive:
            raise RuntimeError("this factorisation was consumed by a later factorize(previous=...)")
        B = np.asarray(B)
        vec = B.ndim == 1
        B2 = B.reshape(self.n, -1)
        if self.real:   # real factors: a complex right-hand side is solved as Re and Im columns
            cplx = np.iscomplexobj(B2)
            Bf = np.asfortranarray(np.hstack([B2.real, B2.imag]) if cplx else B2, dtype=np.float64)
            X = self._h.call(33, Bf, nrhs=Bf.shape[1])
            k = B2.shape[1]
            X = X[:, :k] + 1j * X[:, k:] if cplx else X
        else:
            Bf = np.asfortranarray(B2.astype(np.complex128))
            X = self._h.call(33, Bf, nrhs=Bf.shape[1])
        X = np.ascontiguousarray(X)
        return X[:, 0] if vec else X

    def free(self):
        if self._h is not None:
            self._h.free()
            self._h = None


class PardisoBlockFactorization:
    """pypardiso (real) on the equivalent real system [[Re, −Im], [Im, Re]] [x_r; x_i] = [b_r; b_i]."""

    backend = "pardiso-block"

    def __init__(self, A):
        from pypardiso import PyPardisoSolver
        A = sp.csr_matrix(A)
        Ar, Ai = sp.csr_matrix(A.real), sp.csr_matrix(A.imag)
        self.n = A.shape[0]
        self._M = sp.bmat([[Ar, -Ai], [Ai, Ar]], format="csr")
        self._M.sort_indices()
        self._s = PyPardisoSolver()
        self._s.factorize(self._M)

    def solve(self, B) -> np.ndarray:
        B = np.asarray(B)
        vec = B.ndim == 1
        B2 = B.reshape(self.n, -1).astype(complex)
        rhs = np.vstack([B2.real, B2.imag])
        X = self._s.solve(self._M, rhs)
        X = X[: self.n] + 1j * X[self.n:]
        return X[:, 0] if vec else X

    def free(self):
        self._s.free_memory()


class SuperLUFactorization:
    """SciPy SuperLU in complex arithmetic (the fallback when MKL is absent).

    Ordering: COLAMD (SciPy's default), because minimum degree on Aᵀ + A, which helps a
    compressible block, nearly doubles the fill on the nearly incompressible soft tissue; both
    are selectable.
    """

    backend = "superlu"

    def __init__(self, A, permc_spec: str = "COLAMD", symmetric_mode: bool = False):
        A = sp.csc_matrix(A).astype(np.complex128)
        self.n = A.shape[0]
        self._lu = spla.splu(A, permc_spec=permc_spec,
                             options=dict(SymmetricMode=bool(symmetric_mode)))
        self.nnz_factors = int(self._lu.L.nnz + self._lu.U.nnz)

    def solve(self, B) -> np.ndarray:
        B = np.asarray(B).astype(np.complex128)
        return self._lu.solve(B)

    def free(self):
        self._lu = None


def resolve_backend(backend: str = "auto") -> str:
    """Name of the backend ``factorize`` will use for ``backend``."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose from {BACKENDS}")
    if backend == "auto":
        return "pardiso" if pardiso_available() else "superlu"
    if backend in ("pardiso", "pardiso-block") and not pardiso_available():
        raise ImportError(f"backend {backend!r} needs pypardiso with MKL (pip install pypardiso)")
    return backend


def factorize(A, backend: str = "auto", *, symmetric: bool | None = None, previous=None,
              real_arithmetic: bool = False):
    """Factorise the square sparse matrix A (real or complex) for repeated solves.

    ``symmetric`` (PARDISO only): use the complex-symmetric LDLᵀ (True), the unsymmetric LU
    (False) or detect A = Aᵀ (None). ``previous``: an earlier factorisation from the same
    backend whose symbolic analysis may be reused if the pattern is unchanged (it is consumed).
    ``real_arithmetic`` (PARDISO only): factor a real A in real arithmetic (its solves return
    real arrays for real B). Off by default: the harmonic and ROM paths keep their complex
    factors, whose results the adaptive ROM sampling was measured with.
    Returns an object with ``solve(B)`` for B of shape (n,) or (n, k) and a ``backend`` name.
    """
    A = sp.csr_matrix(A)
    if A.shape[0] != A.shape[1]:
        raise ValueError(f"matrix must be square, got {A.shape}")
    name = resolve_backend(backend)
    if name == "pardiso":
        return PardisoFactorization(A, symmetric=symmetric, previous=previous,
                                    real_arithmetic=real_arithmetic)
    if name == "pardiso-block":
        return PardisoBlockFactorization(A)
    return SuperLUFactorization(A)


def solve(A, B, backend: str = "auto", **kw) -> np.ndarray:
    """One-shot ``factorize(A, backend).solve(B)``."""
    return factorize(A, backend, **kw).solve(B)
