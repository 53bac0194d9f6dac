"""Handle signal sources for the co-simulation master, and a ZOH-stepped python-control block.

Each source gives the handle acceleration held over a communication step: the *step average*
of the signal (exactly or to second order), which removes the half-step delay of left-point
sampling (4.5 degrees at 250 Hz for dt = 50 us)."""
from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

from fingervib.cosim.fmu import AXES
from fmu_src.stepper import zoh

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


class SineSignals(HandleSource):
    """Signals Re(P_j e^{iwt}) named ``names`` (e.g. the shaker's ``shaker_voltage_*``), held
    as exact step averages: mean of e^{iwt} over [t, t+dt] = e^{iwt} (e^{iw dt} - 1)/(iw dt)
    (as ``fmu_src.statespace_fmu``'s sine FMUs)."""

    def __init__(self, freq_hz: float, phasors: Sequence[complex], names: Sequence[str]):
        if not freq_hz > 0:
            raise ValueError("freq_hz must be > 0")
        self.freq_hz = float(freq_hz)
        self.w = 2 * math.pi * self.freq_hz
        self.phasors = np.asarray(phasors, dtype=complex).ravel()
        self.names = tuple(names)
        if self.phasors.size != len(self.names):
            raise ValueError("one phasor per name")

    def sample(self, t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return (np.exp(1j * self.w * t)[:, None] * self.phasors[None, :]).real

    def block(self, t0, dt, n):
        t = t0 + dt * np.arange(n)
        avg = (np.exp(1j * self.w * dt) - 1.0) / (1j * self.w * dt)
        return (np.exp(1j * self.w * t)[:, None] * (avg * self.phasors)[None, :]).real


class SineHandle(SineSignals):
    """Steady sine a(t) = Re(A e^{iwt}) per axis with velocity and displacement consistent with it
    (zero-mean steady state: v = Re(A/(iw) e^{iwt}), d = Re(-A/w^2 e^{iwt})); exact step
    averages (``SineSignals``)."""

    names = tuple(_names("handle_acc") + _names("handle_vel") + _names("handle_disp"))

    def __init__(self, freq_hz: float, acc_phasor: Sequence[complex]):
        if not freq_hz > 0:
            raise ValueError("freq_hz must be > 0")
        w = 2 * math.pi * float(freq_hz)
        A = np.asarray(acc_phasor, dtype=complex).reshape(3)
        super().__init__(freq_hz, np.concatenate([A, A / (1j * w), -A / w ** 2]),
                         type(self).names)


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
