"""Co-simulation of FingerFE.fmu with fmpy as the master (FMI 2.0 co-simulation).

Pieces:

- :class:`FingerFmu` - one FMU instance through fmpy's ``FMU2Slave``; ``initialize()`` resets and
  re-initialises it, so one instance serves many runs (fmi2Reset: ~8 ms per run instead of ~22 ms
  for a new instance). Log messages of the FMU are collected in ``messages``.
- Handle signal sources (pluggable): :class:`SineHandle`, :class:`ChirpHandle`,
  :class:`ArrayHandle`, :class:`CallableHandle` and :class:`StateSpaceHandle` (a ZOH-stepped
  python-control block such as ``lumped.shaker.triaxial_shaker_block`` with a drive callable).
- :class:`ZohBlock` - a python-control ``StateSpace`` stepped by its exact ZOH discretisation,
  used for the optional palm/arm block that exchanges MCP motion and force with the FMU.
- :func:`simulate` - the master loop at a fixed communication step (default 1/20000 s).
- :func:`stepped_sine` - lock-in amplitude/phase over whole periods after the transient
  (settling checked, not assumed); :func:`swept_sine` - H1 estimate from a chirp.

Timing convention. The FMU holds each input over a communication step [t_k, t_k + dt]
(zero-order hold). Holding the *step average* of the handle signal (sources give it exactly or
to second order) instead of its value at t_k removes the half-step delay of left-point sampling
(4.5 degrees at 250 Hz for dt = 50 us). Signals exchanged with the palm/arm block are held at
the linearly extrapolated mid-step value 1.5 z_k - 0.5 z_{k-1} for the same reason. Outputs are
point values at the communication points; the transmissibility is referred to the true
(continuous) handle acceleration at those points.
"""
from __future__ import annotations

import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, fmi2Real, fmi2ValueReference)

from fmu_src.stepper import zoh

DEFAULT_DT = 1.0 / 20000.0
AXES = ("x", "y", "z")
SEGMENTS = ("distal", "middle", "proximal")
#: Palm/arm block outputs (lumped.palm_arm names) feeding FMU inputs.
DEFAULT_PALM_TO_FMU = {f"palm_acc_{a}": f"mcp_acc_{a}" for a in AXES}


class CosimError(RuntimeError):
    """The co-simulation could not run (FMU call failed, signals missing, not converged)."""


# ----------------------------------------------------------------------------------------------
# The FMU
# ----------------------------------------------------------------------------------------------
class FingerFmu:
    """One instance of FingerFE.fmu (or any FMI 2.0 CS FMU with Real variables).

    Use as a context manager or call :meth:`close`. ``messages`` collects
    ``(status, category, text)`` of every message the FMU logs (logging is switched on because
    pythonfmu delivers messages only then).
    """

    def __init__(self, fmu_path: str | Path, instance_name: str = "finger", logging_on: bool = True):
        self.path = Path(fmu_path)
        self.md = read_model_description(str(self.path))
        if self.md.coSimulation is None:
            raise CosimError(f"{self.path} has no co-simulation interface")
        self.unzip_dir = extract(str(self.path))
        self.variables = {v.name: v for v in self.md.modelVariables}
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.inputs = [v.name for v in self.md.modelVariables if v.causality == "input"]
        self.outputs = [v.name for v in self.md.modelVariables if v.causality == "output"]
        self.parameters = [v.name for v in self.md.modelVariables if v.causality == "parameter"]
        self.messages: list[tuple[int, str, str]] = []
        self._callbacks = self._make_callbacks()
        self._fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=self.unzip_dir,
                              modelIdentifier=self.md.coSimulation.modelIdentifier,
                              instanceName=instance_name)
        try:
            self._fmu.instantiate(callbacks=self._callbacks, loggingOn=logging_on)
        except Exception as exc:  # fmpy raises a bare Exception; say what the FMU said
            shutil.rmtree(self.unzip_dir, ignore_errors=True)
            raise CosimError(f"cannot instantiate {self.path.name}: {exc}; FMU said: "
                             f"{self.last_message()}") from exc
        self._needs_reset = False
        self._closed = False
        self.set_io(self.inputs, self.outputs)

    def _make_callbacks(self):
        from fmpy import calloc, free

        def logger(component, instance, status, category, message):
            self.messages.append((int(status), (category or b"").decode("utf-8", "replace"),
                                  (message or b"").decode("utf-8", "replace")))

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(logger)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        return cb

    # -- I/O with preallocated buffers: the per-step cost is what limits the real-time factor ----
    def set_io(self, inputs: Sequence[str], outputs: Sequence[str]) -> None:
        """Choose the inputs written by :meth:`set_inputs` and outputs read by :meth:`get_outputs`."""
        missing = [n for n in list(inputs) + list(outputs) if n not in self.vr]
        if missing:
            raise CosimError(f"FMU has no variables {missing}")
        self.io_inputs, self.io_outputs = list(inputs), list(outputs)
        ni, no = len(inputs), len(outputs)
        self._in_vr = (fmi2ValueReference * ni)(*[self.vr[n] for n in inputs])
        self._in_val = (fmi2Real * ni)()
        self._in_np = np.ctypeslib.as_array(self._in_val) if ni else np.zeros(0)
        self._out_vr = (fmi2ValueReference * no)(*[self.vr[n] for n in outputs])
        self._out_val = (fmi2Real * no)()
        self._out_np = np.ctypeslib.as_array(self._out_val) if no else np.zeros(0)

    def initialize(self, parameters: Mapping[str, float] | None = None, start_time: float = 0.0) -> None:
        """(Reset and) initialise: setupExperiment, parameters, enter/exit initialisation mode."""
        f = self._fmu
        if self._needs_reset:
            f.reset()
        self._needs_reset = True
        f.setupExperiment(startTime=start_time)
        for name, value in (parameters or {}).items():
            if name not in self.vr:
                raise CosimError(f"FMU has no parameter {name!r}")
            f.setReal([self.vr[name]], [float(value)])
        f.enterInitializationMode()
        try:
            f.exitInitializationMode()
        except FMICallException as exc:
            raise CosimError(f"initialisation failed: {exc}; FMU said: {self.last_message()}") from exc

    def last_message(self) -> str:
        return self.messages[-1][2] if self.messages else "(no message)"

    def set_inputs(self, values) -> None:
        self._in_np[:] = values
        status = self._fmu.fmi2SetReal(self._fmu.component, self._in_vr, len(self.io_inputs), self._in_val)
        if status:  # fmpy raises for > warning already; keep the check for other fmpy versions
            raise CosimError(f"fmi2SetReal returned {status}")

    def do_step(self, t: float, dt: float) -> None:
        try:
            self._fmu.fmi2DoStep(self._fmu.component, t, dt, 1)
        except FMICallException as exc:
            raise CosimError(f"doStep at t = {t} s failed: {exc}; FMU said: {self.last_message()}") from exc

    def get_outputs(self) -> np.ndarray:
        """Values of ``io_outputs`` (a view into a reused buffer: copy to keep)."""
        self._fmu.fmi2GetReal(self._fmu.component, self._out_vr, len(self.io_outputs), self._out_val)
        return self._out_np

    def get(self, names: Sequence[str]) -> list[float]:
        return self._fmu.getReal([self.vr[n] for n in names])

    # -- state -------------------------------------------------------------------------------------
    def get_state(self):
        return self._fmu.getFMUstate()

    def set_state(self, state) -> None:
        self._fmu.setFMUstate(state)

    def free_state(self, state) -> None:
        self._fmu.freeFMUstate(state)

    def serialize_state(self, state) -> bytes:
        return self._fmu.serializeFMUstate(state)

    def deserialize_state(self, data: bytes):
        return self._fmu.deSerializeFMUstate(data)

    @property
    def fmu(self) -> FMU2Slave:
        """The underlying fmpy ``FMU2Slave`` (for calls not wrapped here)."""
        return self._fmu

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if self._needs_reset:
                try:
                    self._fmu.terminate()
                except FMICallException:
                    pass  # e.g. after a fatal error: freeing is still required
            self._fmu.freeInstance()
        finally:
            shutil.rmtree(self.unzip_dir, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ----------------------------------------------------------------------------------------------
# Handle signal sources
# ----------------------------------------------------------------------------------------------
def _names(prefix: str) -> list[str]:
    return [f"{prefix}_{a}" for a in AXES]


class HandleSource:
    """Interface: ``names`` of the signals provided; ``block(t0, dt, n)`` -> (n, len(names)) values
    to hold over the steps [t0 + k dt, t0 + (k+1) dt] (step averages, or mid-step values);
    ``sample(t)`` -> (len(t), len(names)) point values (the reference for transfer functions);
    ``reset()`` before a run (stateful sources). Blocks are requested in time order."""

    names: tuple[str, ...] = tuple(_names("handle_acc"))

    def reset(self) -> None:
        pass

    def block(self, t0: float, dt: float, n: int) -> np.ndarray:
        return self.sample(t0 + dt * (np.arange(n) + 0.5))

    def sample(self, t) -> np.ndarray:
        raise NotImplementedError


class SineHandle(HandleSource):
    """Steady sine a(t) = Re(A e^{iwt}) per axis with velocity and displacement consistent with it
    (zero-mean steady state: v = Re(A/(iw) e^{iwt}), d = Re(-A/w^2 e^{iwt})). Step averages are
    exact: mean of e^{iwt} over [t, t+dt] = e^{iwt} (e^{iw dt} - 1)/(iw dt)."""

    names = tuple(_names("handle_acc") + _names("handle_vel") + _names("handle_disp"))

    def __init__(self, freq_hz: float, acc_phasor: Sequence[complex]):
        if not freq_hz > 0:
            raise ValueError("freq_hz must be > 0")
        self.freq_hz = float(freq_hz)
        self.w = 2 * math.pi * self.freq_hz
        A = np.asarray(acc_phasor, dtype=complex).reshape(3)
        self.phasors = np.concatenate([A, A / (1j * self.w), -A / self.w ** 2])

    def sample(self, t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return (np.exp(1j * self.w * t)[:, None] * self.phasors[None, :]).real

    def block(self, t0, dt, n):
        t = t0 + dt * np.arange(n)
        avg = (np.exp(1j * self.w * dt) - 1.0) / (1j * self.w * dt)
        return (np.exp(1j * self.w * t)[:, None] * (avg * self.phasors)[None, :]).real


class ChirpHandle(HandleSource):
    """Logarithmic sweep a(t) = amplitude sin(phi(t)) along ``direction`` from f1 to f2 in T,
    phi(t) = 2 pi f1 T/ln(f2/f1) (exp(t ln(f2/f1)/T) - 1); constant after T (acceleration only;
    mid-step values are held)."""

    def __init__(self, f1_hz: float, f2_hz: float, duration_s: float, amplitude: float = 1.0,
                 direction: str = "x"):
        if not (0 < f1_hz < f2_hz and duration_s > 0):
            raise ValueError("need 0 < f1 < f2 and duration > 0")
        self.f1, self.f2, self.T, self.amplitude = float(f1_hz), float(f2_hz), float(duration_s), float(amplitude)
        self.axis = AXES.index(direction)

    def sample(self, t):
        t = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.T)
        L = math.log(self.f2 / self.f1)
        phi = 2 * math.pi * self.f1 * self.T / L * np.expm1(t * L / self.T)
        out = np.zeros((t.size, 3))
        out[:, self.axis] = self.amplitude * np.sin(phi)
        return out


class ArrayHandle(HandleSource):
    """Tabulated signals (linear interpolation; mid-step values are held)."""

    def __init__(self, t: Sequence[float], values, names: Sequence[str] = tuple(_names("handle_acc"))):
        self.t = np.asarray(t, dtype=float)
        self.values = np.asarray(values, dtype=float).reshape(self.t.size, -1)
        self.names = tuple(names)
        if self.values.shape[1] != len(self.names) or np.any(np.diff(self.t) <= 0):
            raise ValueError("values must be (len(t), len(names)) with t increasing")

    def sample(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return np.column_stack([np.interp(t, self.t, self.values[:, j]) for j in range(len(self.names))])


class CallableHandle(HandleSource):
    """``f(t) -> values`` for each name (default: handle acceleration (3,)); mid-step values held."""

    def __init__(self, f: Callable[[float], Sequence[float]], names: Sequence[str] = tuple(_names("handle_acc"))):
        self.f, self.names = f, tuple(names)

    def sample(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return np.array([np.asarray(self.f(float(ti)), dtype=float).reshape(len(self.names)) for ti in t])


class StateSpaceHandle(HandleSource):
    """Handle motion from a python-control block (e.g. ``lumped.shaker.triaxial_shaker_block``)
    stepped by exact ZOH with ``drive(t) -> inputs`` held at mid-step; provides the block outputs
    named in ``names`` (default: every ``handle_*`` output). Held values are trapezoidal step
    averages (z_k + z_{k+1})/2; ``sample`` is available only for the points already computed."""

    def __init__(self, sys, drive: Callable[[float], Sequence[float]], names: Sequence[str] | None = None):
        self.block_sys = ZohBlock(sys)
        out = self.block_sys.output_names
        self.names = tuple(names) if names is not None else tuple(n for n in out if n.startswith("handle_"))
        self._idx = [out.index(n) for n in self.names]
        self.drive = drive
        self._t: list[float] = []
        self._z: list[np.ndarray] = []

    def reset(self):
        self.block_sys.reset()
        self._t, self._z = [], []

    def block(self, t0, dt, n):
        out = np.empty((n, len(self.names)))
        b = self.block_sys
        for k in range(n):
            t = t0 + k * dt
            u = np.asarray(self.drive(t + 0.5 * dt), dtype=float)
            z0 = b.outputs(u)[self._idx]
            b.step(u, dt)
            z1 = b.outputs(u)[self._idx]
            out[k] = 0.5 * (z0 + z1)
            self._t.append(t)
            self._z.append(z0)
        return out

    def sample(self, t):
        return np.column_stack([np.interp(np.atleast_1d(t), self._t, np.array(self._z)[:, j])
                                for j in range(len(self.names))])


# ----------------------------------------------------------------------------------------------
# LTI block stepped by ZOH (palm/arm, shaker)
# ----------------------------------------------------------------------------------------------
class ZohBlock:
    """x_{k+1} = Ad x_k + Bd u_k (exact ZOH), z_k = C x_k + D u_k, of a python-control
    ``StateSpace`` (named signals) or an ``(A, B, C, D, input_names, output_names)`` tuple."""

    def __init__(self, sys):
        if isinstance(sys, tuple):
            A, B, C, D, inputs, outputs = sys
        else:
            A, B, C, D = sys.A, sys.B, sys.C, sys.D
            inputs, outputs = list(sys.input_labels), list(sys.output_labels)
        self.A, self.B = np.asarray(A, float), np.asarray(B, float)
        self.C, self.D = np.asarray(C, float), np.asarray(D, float)
        self.input_names, self.output_names = list(inputs), list(outputs)
        self.x = np.zeros(self.A.shape[0])
        self._dt = None

    def reset(self):
        self.x = np.zeros_like(self.x)

    def outputs(self, u) -> np.ndarray:
        return self.C @ self.x + self.D @ u

    def step(self, u, dt: float) -> None:
        if self._dt is None or abs(dt - self._dt) > 1e-9 * self._dt:
            self._Ad, self._Bd = zoh(self.A, self.B, dt)
            self._dt = dt
        self.x = self._Ad @ self.x + self._Bd @ u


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
            set_inputs, do_step, get_outputs = fmu.set_inputs, fmu.do_step, fmu.get_outputs
            t0k = self.t0 + self.k * dt
            for i in range(n):
                set_inputs(U[i])
                do_step(t0k + i * dt, dt)
                ys[i] = get_outputs()
            if n:
                self._y_prev = ys[-2].copy() if n > 1 else self.y
                self.y = ys[-1].copy()
        else:
            palm = self.palm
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
        self.k += n
        t_end = self.t0 + (self.k - n + 1 + np.arange(n)) * dt
        return t_end, ys, zs


def simulate(fmu: FingerFmu, source: HandleSource, duration_s: float, dt: float = DEFAULT_DT,
             parameters: Mapping[str, float] | None = None, palm=None,
             palm_to_fmu: Mapping[str, str] | None = None) -> CosimResult:
    """Run the FMU (and optional palm/arm block) for ``duration_s`` at communication step ``dt``.

    ``parameters`` e.g. ``{"grip_force_N_static": 30.0}``. ``palm``: a python-control
    ``StateSpace`` (e.g. ``lumped.palm_arm.palm_arm_block()``) whose inputs are FMU outputs
    (``mcp_force_*``) or handle signals (``handle_disp_*``, ``handle_vel_*``: use a source that
    provides them, e.g. :class:`SineHandle`); its outputs feed FMU inputs by ``palm_to_fmu``
    (default ``palm_acc_* -> mcp_acc_*``, plus equal names).
    """
    n = int(round(duration_s / dt))
    if n < 1:
        raise ValueError("duration shorter than one step")
    run = _Run(fmu, source, parameters, palm, palm_to_fmu, dt)
    y0 = run.y.copy()
    t, ys, zs = run.advance(n)
    tt = np.concatenate([[0.0], t])
    palm_out = None
    if zs is not None:
        palm_out = np.vstack([zs, zs[-1:]])  # palm outputs at t_0..t_{N-1}; last repeated
    return CosimResult(tt, list(fmu.outputs), np.vstack([y0, ys]), source.sample(tt)[:, run._ref_idx],
                       palm_out, list(run.palm.output_names) if run.palm else [])


@dataclass
class SteppedSineResult:
    freqs_hz: np.ndarray
    direction: str
    outputs: list[str]
    H: np.ndarray            # (n_freq, n_outputs) complex: output phasor / handle-acc phasor
    settle_s: np.ndarray     # simulated time before the final window, per frequency
    converged: np.ndarray    # bool per frequency: consecutive windows agreed within rtol

    def output(self, name: str) -> np.ndarray:
        return self.H[:, self.outputs.index(name)]

    def segment(self, segment: str, axis: str | None = None) -> np.ndarray:
        """Complex transmissibility of a segment's acceleration (default: excitation axis)."""
        return self.output(f"{segment}_acc_{axis or self.direction}")

    def transmissibility(self) -> dict[str, np.ndarray]:
        """{segment: complex T per frequency} in the excitation direction."""
        return {s: self.segment(s) for s in SEGMENTS if f"{s}_acc_{self.direction}" in self.outputs}


def stepped_sine(fmu: FingerFmu, freqs_hz: Sequence[float], direction: str = "x", amplitude: float = 1.0,
                 parameters: Mapping[str, float] | None = None, dt: float = DEFAULT_DT, palm=None,
                 palm_to_fmu=None, min_periods: int = 4, min_window_s: float = 0.02,
                 rtol: float = 1e-5, max_settle_s: float = 5.0) -> SteppedSineResult:
    """Stepped-sine co-simulation: per frequency one run (FMU reset), handle acceleration
    ``amplitude cos(2 pi f t)`` along ``direction``.

    The lock-in window covers exactly P whole periods in N steps (the step is shortened to
    P/(f N) <= dt, so no leakage); windows follow each other until two consecutive estimates of
    all outputs agree within ``rtol`` of the largest (the transient has died out), and the last
    one is returned. ``converged`` is False where ``max_settle_s`` ran out first.
    """
    if direction not in AXES:
        raise ValueError(f"direction must be one of {AXES}")
    freqs = np.asarray(freqs_hz, dtype=float)
    if np.any(freqs <= 0) or np.any(freqs >= 0.5 / dt):
        raise ValueError(f"frequencies must lie in (0, {0.5 / dt:g}) Hz (Nyquist of the step)")
    phasor = np.zeros(3, complex)
    phasor[AXES.index(direction)] = amplitude
    H = np.empty((freqs.size, len(fmu.outputs)), complex)
    settle = np.empty(freqs.size)
    conv = np.zeros(freqs.size, bool)
    for i, f in enumerate(freqs):
        P = max(min_periods, math.ceil(min_window_s * f))
        N = math.ceil(P / (f * dt))
        dt_f = P / (f * N)
        run = _Run(fmu, SineHandle(f, phasor), parameters, palm, palm_to_fmu, dt_f)
        w = 2 * math.pi * f
        prev, t_run = None, 0.0
        while True:
            t, ys, _ = run.advance(N)
            est = (2.0 / N) * (np.exp(-1j * w * t) @ ys) / amplitude
            t_run += N * dt_f
            if prev is not None and np.max(np.abs(est - prev)) <= rtol * max(np.max(np.abs(est)), 1e-300):
                conv[i] = True
                break
            if t_run >= max_settle_s:
                break
            prev = est
        H[i] = est
        settle[i] = t_run - N * dt_f
    return SteppedSineResult(freqs, direction, list(fmu.outputs), H, settle, conv)


@dataclass
class SweptSineResult:
    freqs_hz: np.ndarray
    direction: str
    outputs: list[str]
    H1: np.ndarray           # (n_freq, n_outputs) complex
    coherence: np.ndarray    # (n_freq, n_outputs)

    def segment(self, segment: str, axis: str | None = None) -> np.ndarray:
        return self.H1[:, self.outputs.index(f"{segment}_acc_{axis or self.direction}")]


def swept_sine(fmu: FingerFmu, f1_hz: float, f2_hz: float, sweep_s: float, direction: str = "x",
               amplitude: float = 1.0, parameters: Mapping[str, float] | None = None,
               dt: float = DEFAULT_DT, palm=None, palm_to_fmu=None, nperseg: int | None = None,
               lead_s: float = 0.0) -> SweptSineResult:
    """Swept-sine (log chirp f1 -> f2 over ``sweep_s``) co-simulation with the H1 estimator
    H1 = S_xy / S_xx (Welch, Hann window), x = handle acceleration at the communication points,
    y = each FMU output; frequencies restricted to [f1, f2]. ``lead_s`` of simulated time is
    skipped at the start of the estimate."""
    from scipy import signal

    src = ChirpHandle(f1_hz, f2_hz, sweep_s, amplitude, direction)
    res = simulate(fmu, src, sweep_s, dt, parameters, palm, palm_to_fmu)
    skip = int(round(lead_s / dt))
    x = res.reference[skip:, AXES.index(direction)]
    fs = 1.0 / dt
    nperseg = nperseg or min(len(x), 2 ** int(math.log2(max(256, fs / max(f1_hz / 4, 0.5)))))
    f, Sxx = signal.welch(x, fs=fs, nperseg=nperseg)
    H1, coh = [], []
    for j in range(len(res.outputs)):
        y = res.y[skip:, j]
        _, Sxy = signal.csd(x, y, fs=fs, nperseg=nperseg)
        _, Syy = signal.welch(y, fs=fs, nperseg=nperseg)
        H1.append(Sxy / Sxx)
        with np.errstate(invalid="ignore", divide="ignore"):
            coh.append(np.abs(Sxy) ** 2 / (Sxx * Syy))
    sel = (f >= f1_hz) & (f <= f2_hz)
    return SweptSineResult(f[sel], direction, res.outputs, np.array(H1).T[sel], np.array(coh).T[sel])
