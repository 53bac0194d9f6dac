"""The co-simulation master loop at a fixed communication step: handle source → FMU
(↔ the optional palm/arm block exchanging MCP motion and force)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from fingervib import master_kernel
from fingervib.cosim.fmu import AXES, DEFAULT_DT, FingerFmu
from fingervib.cosim.sources import HandleSource, ZohBlock, _names
from fingervib.errors import CosimError
from fmu_src.stepper import zoh

#: Palm/arm block outputs (lumped.palm_arm names) feeding FMU inputs.
DEFAULT_PALM_TO_FMU = {f"palm_acc_{a}": f"mcp_acc_{a}" for a in AXES}


# ----------------------------------------------------------------------------------------------
# Master loop
# ----------------------------------------------------------------------------------------------
@dataclass
class CosimResult:
    t: np.ndarray                 # (N+1,) communication points
    outputs: list[str]
    y: np.ndarray                 # (N+1, len(outputs)) FMU outputs at t
    reference: np.ndarray         # (N+1, 3) handle acceleration at t (point values)
    palm: np.ndarray | None = None  # (N+1, len(palm outputs)) palm/arm outputs at t
    palm_outputs: list[str] = field(default_factory=list)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.y[:, self.outputs.index(name)]


class _Run:
    """State of one master run, advanced block by block (used by simulate and stepped_sine)."""

    def __init__(self, fmu: FingerFmu, source: HandleSource, parameters, palm, palm_to_fmu, dt, t0=0.0):
        self.fmu, self.source, self.dt, self.t0 = fmu, source, float(dt), float(t0)
        if not self.dt > 0:
            raise ValueError("communication step must be > 0")
        self.k = 0
        src_names = list(source.names)
        handle_acc = _names("handle_acc")
        if not set(handle_acc) <= set(src_names):
            raise CosimError(f"handle source must provide {handle_acc}, has {src_names}")
        self._ref_idx = [src_names.index(n) for n in handle_acc]
        self.palm = ZohBlock(palm) if palm is not None else None
        fmu_in = fmu.inputs
        # FMU inputs fed by the source (held step averages) and by the palm block (extrapolated).
        self._src_to_fmu = [(src_names.index(n), j) for j, n in enumerate(fmu_in) if n in src_names]
        self._palm_to_fmu = []
        if self.palm is not None:
            mapping = dict(DEFAULT_PALM_TO_FMU if palm_to_fmu is None else palm_to_fmu)
            for n in self.palm.output_names:
                mapping.setdefault(n, n)
            for pn, fn in mapping.items():
                if fn in fmu_in and pn in self.palm.output_names:
                    self._palm_to_fmu.append((self.palm.output_names.index(pn), fmu_in.index(fn)))
            self._palm_in_src, self._palm_in_fmu = [], []
            for i, n in enumerate(self.palm.input_names):
                if n in fmu.outputs:
                    self._palm_in_fmu.append((i, fmu.outputs.index(n)))
                elif n in src_names:
                    self._palm_in_src.append((i, src_names.index(n)))
                else:
                    raise CosimError(f"palm/arm input {n!r} is neither an FMU output nor a handle signal "
                                     f"({src_names})")
            self.palm.reset()
        fed = {j for _, j in self._src_to_fmu} | {j for _, j in self._palm_to_fmu}
        # Inputs nobody feeds stay 0: e.g. mcp_acc without a palm block = MCP held still.
        self._fmu_u = np.zeros(len(fmu_in))
        self._fed = fed
        fmu.set_io(fmu_in, fmu.outputs)
        source.reset()
        fmu.initialize(parameters, start_time=self.t0)
        self.y = fmu.get_outputs().copy()
        self._y_prev = self.y.copy()
        self._zp_prev = None

    def advance(self, n: int):
        """Run n steps; returns (t (n,), y (n, p)) at the ends of the steps, palm outputs or None."""
        with master_kernel.single_blas_thread():
            return self._advance(n)

    def _advance(self, n: int):
        dt, fmu, u = self.dt, self.fmu, self._fmu_u
        t_start = self.t0 + self.k * dt
        held = self.source.block(t_start, dt, n)
        ys = np.empty((n, len(self.y)))
        zs = None
        if self.palm is None:
            # Fast path (this loop bounds the real-time factor): inputs for the whole block
            # prepared at once, then only the three FMI calls per step.
            U = np.zeros((n, len(u)))
            if self._src_to_fmu:
                si, fj = zip(*self._src_to_fmu)
                U[:, list(fj)] = held[:, list(si)]
            fmu.run_block(U, self.t0 + self.k * dt, dt, ys)
            if n:
                self._y_prev = ys[-2].copy() if n > 1 else self.y
                self.y = ys[-1].copy()
        else:
            ys, zs = self._advance_coupled(n, held, t_start)
        self.k += n
        t_end = self.t0 + (self.k - n + 1 + np.arange(n)) * dt
        return t_end, ys, zs


    # -- the palm/arm coupling as one linear map per step --------------------------------------
    #
    # Per step k (t_k -> t_k+1), with y_k the FMU outputs at t_k, h_k the held source values
    # and p_k their point values at t_k:
    #     zp_k    = Cp xp_k + Dp (S_yp y_k + S_ep p_k)          palm outputs at t_k
    #     u_k     = S_ef h_k + S_pf (1.5 zp_k - 0.5 zp_k-1)     FMU inputs (mid-step extrapolation)
    #     xp_k+1  = Ad xp_k + Bd (S_yp (1.5 y_k - 0.5 y_k-1) + S_ep h_k)
    #     y_k+1   = FMU step with u_k held.
    # With q_k = [xp_k; zp_k-1 (the entries feeding the FMU); yF_k; yF_k-1 (the FMU outputs
    # feeding the palm)] everything but the FMU is linear:
    #     [u_k+1; q_k+1] = M [q_k; y_k+1; h_k; p_k; h_k+1; p_k+1].
    # Row k of the block's array R is [u_k | q_k | y_k+1 | h_k | p_k | h_k+1 | p_k+1], so a
    # step is the FMU's three calls on row k's memory and one np.dot into row k+1: the
    # arithmetic of _advance_coupled_loop (kept as its reference), without its ~20 numpy calls
    # per step. Tests check the two agree to round-off.

    def _coupling_maps(self):
        palm, dt = self.palm, self.dt
        Ad, Bd = zoh(palm.A, palm.B, dt)
        Cp, Dp = palm.C, palm.D
        nx, nz, nup = Ad.shape[0], Cp.shape[0], Bd.shape[1]
        ny, nu, ne = len(self.y), len(self._fmu_u), len(self.source.names)
        zsel = sorted({pi for pi, _ in self._palm_to_fmu})      # palm outputs feeding the FMU
        ysel = sorted({fj for _, fj in self._palm_in_fmu})      # FMU outputs feeding the palm
        def selection(shape, pairs):  # S[row, col] = 1 for each (row, col)
            S = np.zeros(shape)
            for r, c in pairs:
                S[r, c] = 1.0
            return S
        S_yp = selection((nup, ny), self._palm_in_fmu)          # palm inputs <- FMU outputs
        S_ep = selection((nup, ne), self._palm_in_src)          # palm inputs <- source
        S_pf = selection((nu, nz), [(j, pi) for pi, j in self._palm_to_fmu])   # FMU <- palm
        S_ef = selection((nu, ne), [(j, si) for si, j in self._src_to_fmu])    # FMU <- source
        nzs, nys = len(zsel), len(ysel)
        ix = slice(0, nx)
        iz = slice(nx, nx + nzs)
        iy = slice(nx + nzs, nx + nzs + nys)
        iyp = slice(nx + nzs + nys, nx + nzs + 2 * nys)
        nq = nx + nzs + 2 * nys
        Py = np.eye(ny)[ysel]                                  # y -> yF
        Zq = np.zeros((nz, nq))                                # zp_k = Zq q_k + Ze p_k
        Zq[:, ix] = Cp
        Zq[:, iy] = Dp @ S_yp @ Py.T
        Ze = Dp @ S_ep
        Ezp = np.zeros((nz, nq))                               # zp_k-1 (selected entries)
        Ezp[zsel, iz] = np.eye(nzs)
        Uq = S_pf @ (1.5 * Zq - 0.5 * Ezp)
        Uh, Up = S_ef, 1.5 * S_pf @ Ze
        BdY = Bd @ S_yp @ Py.T
        Qq = np.zeros((nq, nq))
        Qq[ix, ix] = Ad
        Qq[ix, iy] = 1.5 * BdY
        Qq[ix, iyp] = -0.5 * BdY
        Qq[iz] = Zq[zsel]
        Qq[iyp, iy] = np.eye(nys)
        Qy = np.zeros((nq, ny))
        Qy[iy] = Py
        Qh = np.zeros((nq, ne))
        Qh[ix] = Bd @ S_ep
        Qp = np.zeros((nq, ne))
        Qp[iz] = Ze[zsel]
        M = np.block([[Uq @ Qq, Uq @ Qy, Uq @ Qh, Uq @ Qp, Uh, Up],
                      [Qq, Qy, Qh, Qp, np.zeros((nq, ne)), np.zeros((nq, ne))]])
        # CSR of M for the C loop: only ~5 % of M is non-zero (selections, the 6-state palm)
        nz = M != 0
        rowptr = np.concatenate([[0], np.cumsum(nz.sum(axis=1))]).astype(np.intc)
        cols = np.nonzero(nz)[1].astype(np.intc)
        M_csr = (rowptr, cols, np.ascontiguousarray(M[nz]))
        return dict(M=np.ascontiguousarray(M), M_csr=M_csr, Uq=Uq, Uh=Uh, Up=Up, Zq=Zq, Ze=Ze, zsel=zsel,
                    ysel=ysel, ix=ix, iz=iz, iy=iy, iyp=iyp, nq=nq, Cp=Cp, Dp=Dp, S_yp=S_yp,
                    S_ep=S_ep)

    def _advance_coupled(self, n: int, held: np.ndarray, t_start: float):
        dt, fmu, palm = self.dt, self.fmu, self.palm
        if getattr(self, "_maps", None) is None:
            self._maps = self._coupling_maps()
        mp = self._maps
        nu, ny, ne, nq = len(self._fmu_u), len(self.y), held.shape[1], mp["nq"]
        ix, iz, iy, iyp, zsel, ysel = (mp[k] for k in ("ix", "iz", "iy", "iyp", "zsel", "ysel"))
        # point values of the handle signals at t_k, for the palm's outputs (feedthrough)
        points = (self.source.sample(t_start + dt * np.arange(n)) if self._palm_in_src
                  else np.zeros((n, ne)))
        q0 = np.zeros(nq)
        q0[ix] = palm.x
        q0[iy] = self.y[ysel]
        q0[iyp] = self._y_prev[ysel]
        if self._zp_prev is None:   # first step of the run: zp_-1 = zp_0 (no extrapolation)
            zp0 = mp["Zq"] @ q0 + mp["Ze"] @ points[0] if n else np.zeros(len(palm.output_names))
            q0[iz] = zp0[zsel]
        else:
            q0[iz] = self._zp_prev[zsel]
        w = nu + nq + ny + 4 * ne
        R = np.zeros((n + 1, w))
        o_y, o_e = nu + nq, nu + nq + ny
        R[0, nu:nu + nq] = q0
        R[0, :nu] = mp["Uq"] @ q0 + mp["Uh"] @ held[0] + mp["Up"] @ points[0] if n else 0.0
        R[:n, o_e:o_e + ne] = held
        R[:n, o_e + ne:o_e + 2 * ne] = points
        R[:n - 1, o_e + 2 * ne:o_e + 3 * ne] = held[1:]
        R[:n - 1, o_e + 3 * ne:o_e + 4 * ne] = points[1:]
        if fmu.io_inputs != fmu.inputs or fmu.io_outputs != fmu.outputs:
            raise CosimError("the coupled run needs the FMU's io set to all inputs and outputs")
        fmu.run_rows(R, n, self.t0 + self.k * dt, dt, o_y, coupling=(mp["M"], mp["M_csr"]))
        ys = R[:n, o_y:o_y + ny].copy()
        # palm outputs at t_k (start of each step), from the states of the rows
        y_start = np.vstack([self.y[None, :], ys[:-1]]) if n else np.zeros((0, ny))
        xp = R[:n, nu + ix.start:nu + ix.stop]
        # einsum, not @: a threaded BLAS gemm here leaves OpenBLAS threads spinning on the
        # other core for the next block's loop (measured: 8.5x instead of 11.8x real time)
        up = np.einsum("kj,ij->ki", y_start, mp["S_yp"]) + np.einsum("kj,ij->ki", points, mp["S_ep"])
        zs = np.einsum("kj,ij->ki", xp, mp["Cp"]) + np.einsum("kj,ij->ki", up, mp["Dp"])
        if n:
            qn = R[n, nu:nu + nq]
            palm.x = qn[ix].copy()
            self._y_prev = ys[-2].copy() if n > 1 else self.y.copy()
            self.y = ys[-1].copy()
            self._zp_prev = zs[-1].copy()
        return ys, zs

    def _advance_coupled_loop(self, n: int, held: np.ndarray, t_start: float):
        """Reference for _advance_coupled: the same coupling, one numpy operation at a time."""
        dt, fmu, u, palm = self.dt, self.fmu, self._fmu_u, self.palm
        ys = np.empty((n, len(self.y)))
        up = np.zeros(len(palm.input_names))
        zs = np.empty((n, len(palm.output_names)))
        # The palm's outputs at t_k take point values of the handle signals at t_k.
        points = self.source.sample(t_start + dt * np.arange(n)) if self._palm_in_src else None
        for i in range(n):
            t = self.t0 + (self.k + i) * dt
            h = held[i]
            for si, j in self._src_to_fmu:
                u[j] = h[si]
            # Palm outputs at t_k use the FMU's output at t_k (the FMU is strictly proper, so
            # this is no algebraic loop even though the palm's acceleration has feedthrough).
            y_mid = 1.5 * self.y - 0.5 * self._y_prev
            for pi, fj in self._palm_in_fmu:
                up[pi] = self.y[fj]
            for pi, si in self._palm_in_src:
                up[pi] = points[i, si]
            zp = palm.outputs(up)
            zp_prev = zp if self._zp_prev is None else self._zp_prev
            for pi, j in self._palm_to_fmu:
                u[j] = 1.5 * zp[pi] - 0.5 * zp_prev[pi]
            for pi, fj in self._palm_in_fmu:
                up[pi] = y_mid[fj]
            for pi, si in self._palm_in_src:
                up[pi] = h[si]  # held over the step like the FMU's handle inputs
            palm.step(up, dt)
            self._zp_prev = zp
            fmu.set_inputs(u)
            fmu.do_step(t, dt)
            self._y_prev = self.y
            self.y = fmu.get_outputs().copy()
            ys[i] = self.y
            zs[i] = zp  # palm outputs at t_k (start of the step)
        return ys, zs


COUPLINGS = ("extrapolated", "jacobi")


def simulate(fmu: FingerFmu, source: HandleSource, duration_s: float, dt: float = DEFAULT_DT,
             parameters: Mapping[str, float] | None = None, palm=None,
             palm_to_fmu: Mapping[str, str] | None = None,
             coupling: str = "extrapolated") -> CosimResult:
    """Run the FMU (and optional palm/arm block) for ``duration_s`` at communication step ``dt``.

    ``parameters`` e.g. ``{"grip_force_N_static": 30.0}``. ``palm``: a python-control
    ``StateSpace`` (e.g. ``lumped.palm_arm.palm_arm_block()``) whose inputs are FMU outputs
    (``mcp_force_*``) or handle signals (``handle_disp_*``, ``handle_vel_*``: use a source that
    provides them, e.g. :class:`SineHandle`); its outputs feed FMU inputs by ``palm_to_fmu``
    (default ``palm_acc_* -> mcp_acc_*``, plus equal names).

    ``coupling``: ``"extrapolated"`` (default: the palm's signals held at mid-step
    extrapolations, its feedthrough evaluated with the finger's current output; the more
    accurate per step) or ``"jacobi"`` (every signal exchanged once per step with its value at
    the step's start: libcosim's fixed-step algorithm, so a run equals libcosim running the
    same blocks as FMUs, ``fmu_src.ssp``; ``fingervib.cosim.jacobi``).
    """
    n = int(round(duration_s / dt))
    if n < 1:
        raise ValueError("duration shorter than one step")
    if coupling not in COUPLINGS:
        raise ValueError(f"coupling must be one of {COUPLINGS}, not {coupling!r}")
    if coupling == "jacobi":
        return _simulate_jacobi(fmu, source, n, dt, parameters, palm, palm_to_fmu)
    run = _Run(fmu, source, parameters, palm, palm_to_fmu, dt)
    y0 = run.y.copy()
    t, ys, zs = run.advance(n)
    tt = np.concatenate([[0.0], t])
    palm_out = None
    if zs is not None:
        palm_out = np.vstack([zs, zs[-1:]])  # palm outputs at t_0..t_{N-1}; last repeated
    return CosimResult(tt, list(fmu.outputs), np.vstack([y0, ys]), source.sample(tt)[:, run._ref_idx],
                       palm_out, list(run.palm.output_names) if run.palm else [])


def jacobi_wiring(fmu, source, palm, palm_to_fmu):
    """(blocks, connections) of ``coupling="jacobi"`` for ``jacobi.JacobiRun``: the same wiring
    as the default coupling (source signals to the FMU inputs of the same name; palm outputs
    by ``palm_to_fmu`` and equal names; palm inputs from FMU outputs or the source, element
    ``"source"``)."""
    from fingervib.cosim.jacobi import FINGER
    src_names = list(source.names)
    handle_acc = _names("handle_acc")
    if not set(handle_acc) <= set(src_names):
        raise CosimError(f"handle source must provide {handle_acc}, has {src_names}")
    conns = [("source", n_, FINGER, n_) for n_ in fmu.inputs if n_ in src_names]
    blocks = {}
    if palm is not None:
        pb = ZohBlock(palm)
        blocks["palm"] = palm
        mapping = dict(DEFAULT_PALM_TO_FMU if palm_to_fmu is None else palm_to_fmu)
        for n_ in pb.output_names:
            mapping.setdefault(n_, n_)
        fed = {c[3] for c in conns}
        conns += [("palm", pn, FINGER, fn) for pn, fn in mapping.items()
                  if fn in fmu.inputs and pn in pb.output_names and fn not in fed]
        for n_ in pb.input_names:
            if n_ in fmu.outputs:
                conns.append((FINGER, n_, "palm", n_))
            elif n_ in src_names:
                conns.append(("source", n_, "palm", n_))
            else:
                raise CosimError(f"palm/arm input {n_!r} is neither an FMU output nor a handle signal "
                                 f"({src_names})")
    return blocks, conns


def _simulate_jacobi(fmu, source, n, dt, parameters, palm, palm_to_fmu) -> CosimResult:
    """``simulate(coupling="jacobi")`` through ``jacobi.simulate_jacobi`` (:func:`jacobi_wiring`)."""
    from fingervib.cosim.jacobi import FINGER, simulate_jacobi
    blocks, conns = jacobi_wiring(fmu, source, palm, palm_to_fmu)
    r = simulate_jacobi(fmu, source, n * dt, dt, parameters, blocks, conns, source_element="source")
    src_names = list(source.names)
    ref = source.sample(r.t)[:, [src_names.index(a) for a in _names("handle_acc")]]
    return CosimResult(r.t, r.names[FINGER], r.values[FINGER], ref,
                       r.values.get("palm"), r.names.get("palm", []))
