"""Frequency sweeps from a few factorisations: a greedy reduced basis with an output error estimate.

(One module of ~600 lines on purpose: the primal basis, the dual basis of the estimator and
the greedy share one set of projected affine terms, updated together at each expansion point;
``fe_core.reduced_basis_split`` adapts it to the finger cut at the MCP.)

The dynamic matrix and the load of a ``SecondOrderModel`` are affine in a few scalar functions
of ω (``affine_terms``)::

    Z(ω) = Σ_i θ_i(ω) A_i      A_i ∈ {K0, K_j (grouped by equal weight), C, M},  θ_i ∈ {1, g̃_j, iω, −ω²}
    b(ω) = Σ_k φ_k(ω) B_k      B_k ∈ {B_K, B_C, B_M},                          φ_k ∈ {1, iω, −ω²}

At an expansion frequency ω_e one factorisation of Z(ω_e) gives, by back-substitution with the
same factors, the responses U = Z⁻¹b to every input column and their ω-derivatives (moment
matching: U' = Z⁻¹(b' − Z'U), U'' = Z⁻¹(b'' − 2Z'U' − Z''U)). They are orthonormalised with
deflation into the primal basis V; the Galerkin model V^H Z(ω) V y = V^H b(ω) is a small dense
solve at any ω, assembled from the per-term reduced matrices V^H A_i V.

Output error estimate (dual-weighted residual). The outputs are y = Cp u. With Z = Zᵀ (checked)
the dual solutions Ψ = Z⁻¹ Cpᵀ give the exact identity Cp (u − V y) = −Ψᵀ r, r = Z V y − b. The
same factorisations give Ψ and its derivatives, which span a second, dual basis W; its Galerkin
solution Ψ ≈ W ψ(ω) turns the identity into the estimate E(ω) = −ψᵀ (Wᵀ r), computed from the
precomputed Wᵀ A_i V and Wᵀ B_k (no full-order vector is touched on the trial grid). The
neglected part, (Ψ − Wψ)ᵀ r, is a product of the dual and the primal errors, so the estimate
becomes exact as both bases converge. Why a separate W: the Galerkin residual is orthogonal to
V itself, so any estimate built inside V alone is zero. The estimate is linear in the reduced
quantities, so its round-off floor is ε times the cancellation in Z V y − b (not √ε, as for a
quadratic residual form).

The transmissibility error of an output group (a point's x, y, z) for a handle excitation e is
‖E_g e‖ / ‖e‖ (eq. 7's T is ‖Y_g e‖ / ‖e‖, so |ΔT| ≤ ‖ΔY_g e‖ / ‖e‖); the greedy indicator is
its maximum over the groups, relative to each group's peak of T over the trial grid.

The relative residual ‖Z V y − b‖ / ‖b‖ is also available (``residual``): from a QR
factorisation of the images [A_i V, B_k], ‖r‖ = ‖R c(ω)‖ with the coefficient vector c of the
terms, again linear in c (no round-off of a Gram form).

Greedy (``ReducedBasisSweep.reduce``): a few log-spaced expansion points, then repeatedly the
trial frequency (dense, log-spaced) where the estimate is largest, until it is below ``tol`` on
the whole trial grid. Everything is SI; frequencies in the API are Hz.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from .harmonic import FrequencyResponse
from .linear_model import SecondOrderModel
from .solvers import common_pattern, factorize, is_symmetric, resolve_backend

log = logging.getLogger(__name__)

Weight = Callable[[np.ndarray], np.ndarray]   # ω (rad/s, array) -> complex weight (array)


# ----------------------------------------------------------------------------------------------
# Affine decomposition
# ----------------------------------------------------------------------------------------------

def _one(w):
    return np.ones_like(np.asarray(w, dtype=float), dtype=complex)


def _i_omega(w):
    return 1j * np.asarray(w, dtype=float)


def _minus_omega2(w):
    return -np.asarray(w, dtype=float) ** 2 + 0j


def _derivative(weight: Weight, order: int) -> Weight:
    """d^order θ / dω^order of a complex weight from a polynomial fit to samples on
    ω·(1 ± 0.05) (Chebyshev points). The Prony weights are rational in ω with poles at i/τ_i,
    at least |ω| away, so a degree-10 fit on ±5 % is accurate far beyond what is needed: the
    derivatives only steer which vectors enter the basis; the Galerkin model itself uses the
    exact weights."""
    if order == 0:
        return weight
    t = np.cos(np.pi * (np.arange(15) + 0.5) / 15)

    def d(w):
        w = np.atleast_1d(np.asarray(w, dtype=float))
        out = np.empty(w.shape, complex)
        for i, wi in enumerate(w):
            h = 0.05 * max(abs(wi), 1.0)
            vals = np.asarray(weight(wi + h * t), complex)
            c = np.polynomial.chebyshev.chebfit(t, vals, 10)
            out[i] = np.polynomial.chebyshev.chebval(0.0, np.polynomial.chebyshev.chebder(
                c, order)) / h**order
        return out
    return d


def _polynomial_weight_derivative(coeffs):
    """Derivatives of θ(ω) = Σ_k coeffs[k] ω^k (exact)."""
    def make(order):
        def d(w):
            w = np.asarray(w, dtype=float)
            p = np.polynomial.polynomial.polyder(np.asarray(coeffs, complex), order)
            return np.polynomial.polynomial.polyval(w, p) + 0j * w
        return d
    return make


_POLYNOMIAL_WEIGHTS = {}   # filled below: the weights 1, iω, −ω² and their exact derivatives


def weight_derivative(weight: Weight, order: int) -> Weight:
    if order == 0:
        return weight
    if weight in _POLYNOMIAL_WEIGHTS:
        return _POLYNOMIAL_WEIGHTS[weight](order)
    return _derivative(weight, order)


_POLYNOMIAL_WEIGHTS.update({_one: _polynomial_weight_derivative([1.0]),
                            _i_omega: _polynomial_weight_derivative([0.0, 1j]),
                            _minus_omega2: _polynomial_weight_derivative([0.0, 0.0, -1.0])})


def affine_terms(model: SecondOrderModel, probe_Hz=(1.0, 37.0, 410.0, 4900.0)):
    """(operator terms [(A_i, θ_i)], load terms [(B_k, φ_k)]) of ``model`` (module docstring).

    Viscoelastic terms whose weights agree on ``probe_Hz`` (e.g. one Prony series for several
    soft-tissue groups) are summed into one term: fewer terms, fewer reduced matrices and
    images."""
    groups = group_by_weight(model.K_visco, probe_Hz)
    ops = [(sp.csr_matrix(model.K0), _one)] + [(sp.csr_matrix(K), w) for K, w in groups]
    ops += [(sp.csr_matrix(model.C), _i_omega), (sp.csr_matrix(model.M), _minus_omega2)]
    loads = [(np.asarray(model.B_K, float), _one), (np.asarray(model.B_C, float), _i_omega)]
    if model.B_M is not None:
        loads.append((np.asarray(model.B_M, float), _minus_omega2))
    # a prescribed-motion model (fe_core.split) also loads through the viscoelastic coupling of
    # its prescribed DOFs: Σ_j w_j(ω) B_j, affine in the same Prony weights (without these
    # terms the MCP columns of the split finger would miss their viscoelastic part)
    loads += [(np.asarray(B, float), w)
              for B, w in group_by_weight(getattr(model, "B_visco", ()), probe_Hz)]
    return ops, loads


def group_by_weight(terms, probe_Hz=(1.0, 37.0, 410.0, 4900.0)):
    """[(A, w)] with the terms whose weights agree on ``probe_Hz`` summed into one."""
    w_probe = 2 * np.pi * np.asarray(probe_Hz, float)
    groups: list[list] = []
    for A, w in terms:
        vals = np.asarray(w(w_probe), dtype=complex)
        for g in groups:
            if np.allclose(vals, g[2], rtol=1e-14, atol=0.0):
                g[0] = g[0] + A
                break
        else:
            groups.append([A, w, vals])
    return [(A, w) for A, w, _ in groups]


def _sparse_times(A: sp.spmatrix, X: np.ndarray) -> np.ndarray:
    """A X for a real sparse A: a complex X as two real products (SciPy would otherwise copy A
    to complex for every product)."""
    if np.iscomplexobj(X) and not np.iscomplexobj(A.data):
        return A @ X.real + 1j * (A @ X.imag)
    return A @ X


def _herm_times(V: np.ndarray, X: np.ndarray) -> np.ndarray:
    """V^H X without forming conj(V) (an n × r copy): conj(Vᵀ conj(X)), the conjugates of the
    small factors only."""
    if not np.iscomplexobj(V):
        return V.T @ X
    return (V.T @ np.conj(X)).conj()


def _append_rows(old, new):
    return new if old is None or old.shape[1] == 0 else np.concatenate([old, new], axis=1)


def _append_cols(old, new):
    return new if old is None or old.shape[2] == 0 else np.concatenate([old, new], axis=2)


def _weights(terms, w, order=0) -> np.ndarray:
    """(n_term, n_freq) complex weights (or their derivatives) at ω = w (array)."""
    w = np.atleast_1d(np.asarray(w, float))
    return np.stack([np.broadcast_to(weight_derivative(t[1], order)(w), w.shape)
                     for t in terms]).astype(complex)


# ----------------------------------------------------------------------------------------------
# Orthonormalisation with deflation
# ----------------------------------------------------------------------------------------------

def orthonormal_extension(V: np.ndarray, X: np.ndarray, rank_rtol: float = 1e-10) -> np.ndarray:
    """Orthonormal columns spanning the part of span(X) not in span(V) (V orthonormal).

    Each candidate is scaled to unit norm first (values and derivatives have different units),
    projected out of V twice (block classical Gram–Schmidt with re-orthogonalisation, as
    accurate as modified Gram–Schmidt), and a column-pivoted QR keeps the directions whose
    remaining norm exceeds ``rank_rtol`` (deflation: a candidate already in the span adds
    nothing)."""
    X = np.array(X, copy=True)
    norms = np.linalg.norm(X, axis=0)
    X = X[:, norms > 0] / norms[norms > 0]
    if X.shape[1] == 0:
        return X
    for _ in range(2):
        if V.shape[1]:
            X -= V @ _herm_times(V, X)
    Q, R, _ = sla.qr(X, mode="economic", pivoting=True)
    d = np.abs(np.diag(R))
    keep = int(np.sum(d > rank_rtol))
    Q = Q[:, :keep]
    if V.shape[1] and keep:   # QR's own round-off: one more pass against V and within Q
        Q -= V @ _herm_times(V, Q)
        Q, _ = np.linalg.qr(Q)
    return Q


# ----------------------------------------------------------------------------------------------
# Small dense pieces (pure functions)
# ----------------------------------------------------------------------------------------------

def assemble_reduced(mats: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Σ_i θ_i(ω_f) mats[i] for every frequency: (n_freq, a, b) from mats (n_term, a, b) and
    theta (n_term, n_freq)."""
    return np.einsum("tf,tab->fab", theta, mats, optimize=True)


def output_groups_by_prefix(output_names: Sequence[str],
                            comps=("x", "y", "z")) -> dict[str, list[int]]:
    """{prefix: [indices of prefix_x, prefix_y, prefix_z]} for every complete triple (the
    points whose transmissibility eq. 7 defines)."""
    names = list(output_names)
    groups = {}
    for nm in names:
        pre, _, c = nm.rpartition("_")
        if c == comps[0] and all(f"{pre}_{cc}" in names for cc in comps):
            groups[pre] = [names.index(f"{pre}_{cc}") for cc in comps]
    return groups


def transmissibility_error(E: np.ndarray, groups: dict, excitation) -> np.ndarray:
    """(n_freq, n_group) bound ‖E_g e‖ / ‖e‖ on |ΔT| of each group from an output error E
    (n_freq, p, m) of the displacement per unit handle displacement."""
    e = np.asarray(excitation, complex)
    Ee = np.einsum("fpm,m->fp", E, e)
    return np.stack([np.linalg.norm(Ee[:, idx], axis=1) for idx in groups.values()],
                    axis=1) / np.linalg.norm(e)


def transmissibility_of(Y: np.ndarray, groups: dict, excitation) -> np.ndarray:
    """(n_freq, n_group) T = ‖Y_g e‖ / ‖e‖ (eq. 7, ``fe_core.harmonic.transmissibility``)."""
    return transmissibility_error(Y, groups, excitation)


# ----------------------------------------------------------------------------------------------
# The reductor
# ----------------------------------------------------------------------------------------------

@dataclass
class GreedyStep:
    f_Hz: float                 # expansion frequency added
    estimate_before: float      # indicator there before adding it (inf for the initial points)
    basis_size: int
    dual_basis_size: int
    max_estimate_after: float   # max of the indicator on the trial grid after adding it
    wall_s: float               # time of this step (estimate on the trial grid + expansion)


@dataclass
class ReducedBasisSweep:
    """Greedy reduced-basis model of ``model`` on [f_min_Hz, f_max_Hz] (module docstring).

    ``tol``: target of the indicator, the estimated max |ΔT| of any output group relative to its
    peak (1e-3 = 0.1 % of peak). ``n_moments``: the value and this many − 1 ω-derivatives per
    expansion point (back-substitutions are ~30× cheaper than a factorisation, so several per
    point). ``real_basis``: split every vector into real and imaginary parts (a real basis, real
    reduced matrices, twice the columns). Measured on the coarse finger at 30 N (5 moments,
    tol 5e-4): real 14 factorisations, 420 columns, 79 s; complex 15 factorisations, 225
    columns, 48 s, same error (0.04 % of peak) — the dense reduced solves on the trial grid,
    cubic in the basis size, decide it, so complex is the default; 8 moments: 10
    factorisations, 240 columns, 44 s (the default: fewer factorisations for the same basis). ``dual_moments``,
    ``real_dual_basis``: the same for the dual basis W, which only has to make the estimate
    good to a factor (the values alone suffice: estimate/true 0.4–1.7 measured).
    ``points_per_step``: expansion points a greedy step may add, at the largest local maxima of
    the indicator above ``tol`` (1: the classical greedy). Why more: every step evaluates the
    indicator on the whole trial grid, small dense solves cubic in the basis size; with six
    inputs (the split finger) that, not the factorisations, is the cost of a step.

    Outputs are affine in ω too (``_output_terms``): y = Σ_k χ_k(ω) C_k u + Σ_k χ_k(ω) D_k e
    (here one term, Cp); a subclass with force outputs (``fe_core.reduced_basis_split``) adds
    its terms, and the dual basis then spans Z⁻¹ C_kᵀ of every term.
    """
    model: SecondOrderModel
    f_min_Hz: float
    f_max_Hz: float
    tol: float = 3e-4
    backend: str = "auto"
    n_trial: int = 400
    n_initial: int = 3
    n_moments: int = 8
    real_basis: bool = False
    dual_moments: int = 1
    real_dual_basis: bool = False
    excitation: tuple = (1.0, 1.0, 1.0)
    max_points: int = 40
    rank_rtol: float = 1e-10
    progress: bool = False
    points_per_step: int = 1
    initial_Hz: tuple | None = None
    n_greedy_trial: int | None = None
    moment_store: dict | None = None
    share_Hz: tuple = ()
    # filled by reduce()
    trace: list = field(default_factory=list, init=False)
    expansion_Hz: list = field(default_factory=list, init=False)
    n_factorisations: int = field(default=0, init=False)
    n_back_substitutions: int = field(default=0, init=False)

    def __post_init__(self):
        if not (0 < self.f_min_Hz < self.f_max_Hz):
            raise ValueError("need 0 < f_min_Hz < f_max_Hz")
        if not (1 <= self.n_moments <= 8 and 1 <= self.dual_moments <= 8):
            raise ValueError("n_moments and dual_moments must be 1 … 8")
        mats = [self.model.M, self.model.C, self.model.K0] + [K for K, _ in self.model.K_visco]
        self.symmetric = all(is_symmetric(A) for A in mats)
        if not self.symmetric:
            raise NotImplementedError("the dual-weighted estimate uses Z = Zᵀ; this model is "
                                      "not symmetric")
        self.ops, self.loads = affine_terms(self.model)
        # all terms on one sparsity pattern: Z(ω) and its ω-derivatives are then linear
        # combinations of data arrays, and PARDISO keeps its analysis from point to point
        self._pattern, self._term_data = common_pattern([A for A, _ in self.ops])
        self.backend_name = resolve_backend(self.backend)
        self.Cp = sp.csr_matrix(self.model.Cp)
        self.out_terms = self._output_terms()
        self.feed_terms = self._feedthrough_terms()
        self.groups = output_groups_by_prefix(self.model.output_names) or {
            "all": list(range(self.model.n_outputs))}
        self.trial_Hz = np.geomspace(self.f_min_Hz, self.f_max_Hz, self.n_trial)
        n = self.model.n_dof
        dt = float if self.real_basis else complex
        self.V = np.zeros((n, 0), dt)
        self.W = np.zeros((n, 0), float if self.real_dual_basis else complex)
        self._fact = None
        self._qr = None
        self._derivative_cache: dict = {}
        self._full_grid = not self.n_greedy_trial

    def _output_terms(self) -> list:
        """[(C_k sparse (p, n), χ_k)]: the outputs' state part Σ χ_k(ω) C_k u."""
        return [(self.Cp, _one)]

    def _feedthrough_terms(self) -> list:
        """[(D_k (p, m), χ_k)]: the outputs' input part Σ χ_k(ω) D_k (none here)."""
        return []

    # ---- building ----------------------------------------------------------------------------

    def _combination(self, w: float, order: int) -> sp.csr_matrix:
        """Z^(order)(ω) = Σ_i θ_i^(order)(ω) A_i on the common pattern."""
        th = _weights(self.ops, w, order)[:, 0]
        data = sum(complex(t) * d for t, d in zip(th, self._term_data) if t != 0)
        P = self._pattern
        return sp.csr_matrix((data, P.indices, P.indptr), shape=P.shape)

    def _Zprime_times(self, w: float, X: np.ndarray, order: int) -> np.ndarray:
        """Z^(order)(ω) X (each derivative matrix formed once per expansion point)."""
        key = (w, order)
        if key not in self._derivative_cache:
            self._derivative_cache = {k: v for k, v in self._derivative_cache.items()
                                      if k[0] == w}
            self._derivative_cache[key] = self._combination(w, order)
        return self._derivative_cache[key] @ X

    def _factor(self, w: float):
        self._fact = factorize(self._combination(w, 0), self.backend_name,
                               symmetric=True if self.backend_name == "pardiso" else None,
                               previous=self._fact)
        self.n_factorisations += 1

    def _moments(self, w: float, rhs: list[np.ndarray], n_moments: int) -> list[np.ndarray]:
        """Taylor moments [U, U', U'', ...] (n_moments of them) of Z(ω) U = b(ω) at ω = w, with
        rhs[k] = b^(k)(w), by back-substitution with the current factors (Leibniz):
        U^(k) = Z⁻¹ (b^(k) − Σ_{j=1..k} C(k, j) Z^(j) U^(k−j))."""
        from math import comb
        U = [self._fact.solve(rhs[0])]
        for k in range(1, n_moments):
            f = rhs[k].copy()
            for j in range(1, k + 1):
                f -= comb(k, j) * self._Zprime_times(w, U[k - j], j)
            U.append(self._fact.solve(f))
        self.n_back_substitutions += sum(u.shape[1] for u in U)
        return U

    def _split(self, X: np.ndarray) -> np.ndarray:  # primal candidates
        return np.hstack([X.real, X.imag]) if self.real_basis else X

    def add_expansion_point(self, f_Hz: float) -> None:
        """One factorisation at f_Hz: primal and dual moments into V and W (the moments
        taken from ``moment_store`` if it holds f_Hz, and put there if f_Hz is in
        ``share_Hz``: another reductor of the same model, e.g. the neighbouring band of
        ``fe_core.reduced_basis_split.BandedSplitReducedBasis``, then needs no factorisation
        there)."""
        key = float(f_Hz)
        store = self.moment_store
        if store is not None and key in store:
            shared = any(np.isclose(key, self.share_Hz, rtol=1e-12))
            U, Psi = store[key] if shared else store.pop(key)
        else:
            U, Psi = self._expansion_moments(key)
            if store is not None and any(np.isclose(key, self.share_Hz, rtol=1e-12)):
                store[key] = (U, Psi)
        newV = orthonormal_extension(self.V, self._split(np.hstack(U)), self.rank_rtol)
        Psi = np.hstack(Psi)
        newW = orthonormal_extension(self.W, np.hstack([Psi.real, Psi.imag])
                                     if self.real_dual_basis else Psi, self.rank_rtol)
        self.expansion_Hz.append(float(f_Hz))
        self._extend_projections(newV, newW)

    def _expansion_moments(self, f_Hz: float):
        w = 2 * np.pi * float(f_Hz)
        self._factor(w)
        m = self.model.n_inputs
        b = [sum(complex(p) * B for p, (B, _) in zip(_weights(self.loads, w, k)[:, 0],
                                                      self.loads)).reshape(-1, m)
             for k in range(self.n_moments)]
        U = self._moments(w, b, self.n_moments)
        # dual right-hand sides: every output term's C_kᵀ (constant in ω; the dual solution of
        # an ω-dependent output Σ χ_k C_k and its derivatives lie in the span of these moments)
        CpT = np.hstack([C.T.toarray() for C, _ in self.out_terms]).astype(complex)
        CpT = CpT[:, np.abs(CpT).sum(axis=0) > 0]
        Psi = self._moments(w, [CpT] + [np.zeros_like(CpT)] * (self.dual_moments - 1),
                            self.dual_moments)
        return U, Psi

    def _extend_projections(self, newV: np.ndarray, newW: np.ndarray) -> None:
        """Append the basis vectors newV (to V) and newW (to W) and extend every reduced
        quantity the trial-grid evaluations use by their rows and columns only.

        Only the images A_i newV, A_i newW of the new vectors are formed, and not kept: every
        A_i is real symmetric (checked in ``__post_init__``), so V^H A_i V is Hermitian (its new
        rows are the conjugate transpose of its new columns' old part) and the new rows of
        Wᵀ A_i V are (A_i newW)ᵀ V. Why: the images of the whole basis, kept per term, were
        6 × n × r complex numbers (1.5 GB at 790 columns on the coarse finger, 3× that on
        default) and re-stacking them at every point cost more than the projections."""
        r0, d0 = self.V.shape[1], self.W.shape[1]
        self.V = np.hstack([self.V, newV])
        self.W = np.hstack([self.W, newW])
        V, W = self.V, self.W
        k, kw = newV.shape[1], newW.shape[1]
        n_op = len(self.ops)
        Ar = np.zeros((n_op, r0 + k, r0 + k), complex)
        Aw = np.zeros((n_op, d0 + kw, d0 + kw), complex)
        Xwv = np.zeros((n_op, d0 + kw, r0 + k), complex)
        if r0:
            Ar[:, :r0, :r0] = self.Ar
            Xwv[:, :d0, :r0] = self.Xwv
        if d0:
            Aw[:, :d0, :d0] = self.Aw
        for t, (A, _) in enumerate(self.ops):
            AVn = _sparse_times(A, newV)
            col = _herm_times(V, AVn)                 # V^H A newV, (r, k)
            Ar[t, :, r0:] = col
            Ar[t, r0:, :r0] = col[:r0].conj().T      # newV^H A V_old (A Hermitian)
            Xwv[t, :, r0:] = W.T @ AVn                # Wᵀ A newV
            del AVn
            AWn = _sparse_times(A, newW)
            colw = _herm_times(W, AWn)
            Aw[t, :, d0:] = colw
            Aw[t, d0:, :d0] = colw[:d0].conj().T
            if r0:
                Xwv[t, d0:, :r0] = AWn.T @ V[:, :r0]  # newWᵀ A V_old = (A newW)ᵀ V_old
        self.Ar, self.Aw, self.Xwv = Ar, Aw, Xwv
        self.Br = _append_rows(getattr(self, "Br", None),
                               np.stack([_herm_times(newV, B) for B, _ in self.loads]))  # V^H B_k
        self.Bw = _append_rows(getattr(self, "Bw", None),
                               np.stack([newW.T @ B for B, _ in self.loads]))           # Wᵀ B_k
        self.Cr = _append_cols(getattr(self, "Cr", None),
                               np.stack([np.asarray(C @ newV) for C, _ in self.out_terms]))  # C_k V
        self.Cw = _append_rows(getattr(self, "Cw", None),
                               np.stack([np.asarray(C @ newW.conj()).T
                                         for C, _ in self.out_terms]))   # W^H C_kᵀ
        self._qr = None

    def free(self):
        if self._fact is not None and hasattr(self._fact, "free"):
            self._fact.free()
        self._fact = None
        self._derivative_cache = {}

    # ---- reduced evaluations ------------------------------------------------------------------

    #: frequencies per block of the reduced evaluations: the assembled (n_freq, r, r) matrices
    #: of a 500-column basis on a 400-point grid would be 1.6 GB at once
    CHUNK = 32

    def _reduced(self, f_Hz, want_estimate: bool):
        w = 2 * np.pi * np.atleast_1d(np.asarray(f_Hz, float))
        if w.size > self.CHUNK:
            parts = [self._reduced(w[k:k + self.CHUNK] / (2 * np.pi), want_estimate)
                     for k in range(0, w.size, self.CHUNK)]
            return tuple(None if parts[0][i] is None else np.concatenate([p[i] for p in parts])
                         for i in range(3))
        th, ph = _weights(self.ops, w), _weights(self.loads, w)
        y = np.linalg.solve(assemble_reduced(self.Ar, th), assemble_reduced(self.Br, ph))
        chi = _weights(self.out_terms, w)
        Y = np.einsum("fpr,frm->fpm", assemble_reduced(self.Cr, chi), y)
        if self.feed_terms:
            Y = Y + assemble_reduced(np.stack([D for D, _ in self.feed_terms]).astype(complex),
                                     _weights(self.feed_terms, w))
        if not want_estimate:
            return Y, y, None
        psi = np.linalg.solve(assemble_reduced(self.Aw, th), assemble_reduced(self.Cw, chi))
        Wr = (np.einsum("fab,fbm->fam", assemble_reduced(self.Xwv, th), y)
              - assemble_reduced(self.Bw, ph))                    # Wᵀ (Z V y − b)
        E = -np.einsum("fdp,fdm->fpm", psi, Wr)                   # ≈ C(ω) (u − V y)
        return Y, y, E

    def solve(self, f_Hz, fields: bool = False):
        """Reduced outputs Y (n_freq, p, m) at f_Hz (and the full fields V y (n_freq, n, m))."""
        Y, y, _ = self._reduced(f_Hz, False)
        if fields:
            return Y, np.einsum("nr,frm->fnm", self.V, y)
        return Y

    def output_error_estimate(self, f_Hz) -> np.ndarray:
        """Estimated error (n_freq, p, m) of the reduced outputs: ≈ Y_true − Y_reduced."""
        return self._reduced(f_Hz, True)[2]

    def transmissibility_estimate(self, f_Hz):
        """(T (n_freq, n_group), estimated |ΔT| (n_freq, n_group), peak of T per group over
        the trial grid)."""
        Y, _, E = self._reduced(f_Hz, True)
        e = self.excitation
        T = transmissibility_of(Y, self.groups, e)
        dT = transmissibility_error(E, self.groups, e)
        f = np.atleast_1d(np.asarray(f_Hz, float))
        on_trial = self._on_grid(f)
        peak = T.max(axis=0) if on_trial else transmissibility_of(
            self.solve(self.trial_Hz), self.groups, e).max(axis=0)
        return T, dT, peak

    def estimate(self, f_Hz) -> np.ndarray:
        """The greedy indicator (n_freq,): estimated max over output groups of |ΔT| / peak T."""
        _, dT, peak = self.transmissibility_estimate(f_Hz)
        return (dT / peak).max(axis=1)

    def residual(self, f_Hz) -> np.ndarray:
        """‖Z(ω) V y − b(ω)‖ / ‖b(ω)‖ per input column (n_freq, m), from a QR factorisation of
        the term images [A_i V, B_k] (computed once per basis)."""
        if self._qr is None:
            imgs = [_sparse_times(A, self.V) for A, _ in self.ops] + [
                B.astype(self.V.dtype) for B, _ in self.loads]
            _, R = np.linalg.qr(np.hstack(imgs))
            self._qr = R
        w = 2 * np.pi * np.atleast_1d(np.asarray(f_Hz, float))
        th, ph = _weights(self.ops, w), _weights(self.loads, w)
        _, y, _ = self._reduced(f_Hz, False)
        m = self.model.n_inputs
        eye = np.eye(m)
        # coefficients of the images: θ_i y for each A_i V block, −φ_k e_j for each B_k
        c = np.concatenate([th[i][:, None, None] * y for i in range(len(self.ops))]
                           + [np.broadcast_to(-ph[k][:, None, None] * eye, (w.size, m, m))
                              for k in range(len(self.loads))], axis=1)
        r = np.linalg.norm(np.einsum("qc,fcm->fqm", self._qr, c), axis=1)
        b = assemble_reduced(np.stack([B for B, _ in self.loads]).astype(complex), ph)
        return r / np.linalg.norm(b, axis=1)

    # ---- greedy --------------------------------------------------------------------------------

    def initial_points(self) -> np.ndarray:
        """``initial_Hz`` if given, else ``n_initial`` log-spaced inside the band (one in the
        log-middle if 0)."""
        if self.initial_Hz is not None:
            return np.asarray(self.initial_Hz, float)
        k = max(self.n_initial, 1)
        return np.geomspace(self.f_min_Hz, self.f_max_Hz, k + 2)[1:-1]

    def start(self) -> None:
        """The initial expansion points (:meth:`initial_points`)."""
        t0 = time.perf_counter()
        for f in self.initial_points():
            self.add_expansion_point(float(f))
            self.trace.append(GreedyStep(float(f), np.inf, self.V.shape[1], self.W.shape[1],
                                         np.nan, time.perf_counter() - t0))

    def greedy_grid(self) -> np.ndarray:
        """The frequencies a greedy step evaluates the indicator on: the trial grid, or, with
        ``n_greedy_trial`` and until the indicator is below ``tol`` there, about that many of
        its points (every k-th, both ends kept). Why: a step's cost is the dense reduced
        solves on this grid, cubic in the basis size; the full grid still decides convergence
        (``greedy_step``)."""
        n = self.trial_Hz.size
        if self._full_grid or self.n_greedy_trial >= n:
            return self.trial_Hz
        step = int(np.ceil(n / self.n_greedy_trial))
        return self.trial_Hz[np.unique(np.r_[np.arange(0, n, step), n - 1])]

    def _on_grid(self, f: np.ndarray) -> bool:
        """Whether f is the trial grid or the greedy's working grid (whose peaks may then be
        taken from f itself: on the working grid they are at most the trial grid's, so the
        relative indicator there is, if anything, too large)."""
        return any(f.shape == g.shape and np.array_equal(f, g)
                   for g in (self.trial_Hz, self.greedy_grid()))

    def greedy_step(self) -> float | None:
        """One greedy step: the indicator on the trial grid; if its maximum exceeds ``tol``,
        that trial frequency becomes an expansion point. Returns it, or None when converged
        (or when the maximum sits on an existing expansion point or at ``max_points``)."""
        t0 = time.perf_counter()
        grid = self.greedy_grid()
        ind = self.estimate(grid)
        if ind.max() <= self.tol and not self._full_grid:
            # converged on the working grid: the full trial grid decides (and the greedy goes
            # on there if it is not converged)
            self._full_grid = True
            grid = self.trial_Hz
            ind = self.estimate(grid)
        self.trace[-1].max_estimate_after = float(ind.max())
        k = int(np.argmax(ind))
        f_next = float(grid[k])
        if (ind[k] <= self.tol or len(self.expansion_Hz) >= self.max_points
                or np.any(np.isclose(self.expansion_Hz, f_next, rtol=1e-9))):
            return None
        picks = [k]
        if self.points_per_step > 1:
            # further local maxima above tol, largest first, none on an expansion point
            loc = [j for j in np.argsort(ind)[::-1]
                   if j != k and ind[j] > self.tol
                   and ind[j] >= ind[max(j - 1, 0)] and ind[j] >= ind[min(j + 1, ind.size - 1)]
                   and not np.any(np.isclose(self.expansion_Hz, grid[j], rtol=1e-9))]
            room = self.max_points - len(self.expansion_Hz) - 1
            picks += loc[:max(0, min(self.points_per_step - 1, room))]
        for j in picks:
            f = float(grid[j])
            self.add_expansion_point(f)
            self.trace.append(GreedyStep(f, float(ind[j]), self.V.shape[1], self.W.shape[1],
                                         np.nan, time.perf_counter() - t0))
            if self.progress:   # a progress line (the CLI shows fe_core's INFO records)
                log.info(f"reduced basis: +{f:.1f} Hz (estimate {ind[j]:.2e}), basis "
                         f"{self.V.shape[1]}/{self.W.shape[1]}, {time.perf_counter() - t0:.1f} s")
        return f_next

    def reduce(self, keep_factor: bool = False) -> "ReducedBasisSweep":
        """Greedy (``start``, then ``greedy_step`` until converged). Returns self; ``trace``
        records every step (``GreedyStep.wall_s``: that step's time). ``keep_factor``: keep
        the last factorisation (``_fact``) for another reductor of the same model, whose first
        factorisation then reuses its symbolic analysis (PARDISO); the caller frees it."""
        ok = False
        try:
            if not self.expansion_Hz:
                self.start()
            while self.greedy_step() is not None:
                pass
            ok = True
        finally:
            if not (keep_factor and ok):
                self.free()
            self._derivative_cache = {}
        if not self._full_grid:   # stopped (max_points) before the full grid was checked
            self._full_grid = True
            self.trace[-1].max_estimate_after = float(self.estimate(self.trial_Hz).max())
        self.max_trial_estimate = float(self.trace[-1].max_estimate_after)
        self.converged = self.max_trial_estimate <= self.tol
        return self


def solve_harmonic_reduced(model: SecondOrderModel, freqs_Hz, tol: float = 3e-4,
                           backend: str = "auto", progress: bool = False, field_freqs_Hz=None,
                           f_range_Hz: tuple[float, float] | None = None,
                           **reductor_options) -> FrequencyResponse:
    """``fe_core.harmonic.solve_harmonic``'s result from a greedy reduced basis.

    Same ``FrequencyResponse`` (Y per unit handle displacement, same names); ``meta`` records
    the factorisations, back-substitutions, basis sizes, expansion frequencies, the greedy trace
    and the maximum estimated |ΔT| / peak on the trial grid and on ``freqs_Hz``. The basis is
    built for ``f_range_Hz`` (default: the range of the positive ``freqs_Hz``); f = 0 is solved
    in the reduced model too (the static response is in its span only approximately, and the
    estimate covers it)."""
    freqs = np.atleast_1d(np.asarray(freqs_Hz, float))
    if np.any(freqs < 0):
        raise ValueError("frequencies must be ≥ 0")
    pos = freqs[freqs > 0]
    lo, hi = f_range_Hz if f_range_Hz is not None else (pos.min(), pos.max())
    t0 = time.perf_counter()
    rb = ReducedBasisSweep(model, lo, hi, tol=tol, backend=backend, progress=progress,
                           **reductor_options).reduce()
    t_build = time.perf_counter() - t0
    Y = rb.solve(freqs)
    _, dT, peak = rb.transmissibility_estimate(freqs)
    t_eval = time.perf_counter() - t0 - t_build
    want = np.atleast_1d(np.asarray([] if field_freqs_Hz is None else field_freqs_Hz, float))
    for ff in want:
        if not np.any(np.isclose(freqs, ff, rtol=1e-9, atol=1e-12)):
            raise ValueError(f"field frequency {ff} Hz is not in freqs_Hz")
    fields = rb.solve(want, fields=True)[1] if want.size else None
    meta = {"method": "reduced_basis", "tol": tol,
            "n_factorisations": rb.n_factorisations,
            "n_back_substitutions": rb.n_back_substitutions,
            "basis_size": int(rb.V.shape[1]), "dual_basis_size": int(rb.W.shape[1]),
            "expansion_Hz": list(rb.expansion_Hz),
            "max_estimate_trial": rb.max_trial_estimate, "converged": rb.converged,
            "max_estimate": float((dT / peak).max()),
            "estimate_groups": list(rb.groups), "estimate_T_error": dT,   # (n_freq, n_group)
            "trace": [vars(s) for s in rb.trace],
            "build_s": t_build, "eval_s": t_eval}
    return FrequencyResponse(freqs_Hz=freqs, Y=Y, input_names=tuple(model.input_names),
                             output_names=tuple(model.output_names), backend=rb.backend_name,
                             n_dof=model.n_dof, field_freqs_Hz=want, fields=fields, meta=meta)
