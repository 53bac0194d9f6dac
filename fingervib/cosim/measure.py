"""Frequency responses measured by co-simulation: stepped sine (lock-in over whole periods
once the transient has died out, settling checked, not assumed) and swept sine (H1 from a
chirp)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from fe_core.geometry import SEGMENTS
from fingervib.cosim.fmu import AXES, DEFAULT_DT, FingerFmu
from fingervib.cosim.master import COUPLINGS, _Run, jacobi_wiring, simulate
from fingervib.cosim.sources import ChirpHandle, SineHandle
from lumped.signals import whole_period_phasors, whole_period_window

@dataclass
class FmuSteppedSineResult:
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
                 rtol: float = 1e-5, max_settle_s: float = 5.0,
                 coupling: str = "extrapolated") -> FmuSteppedSineResult:
    """Stepped-sine co-simulation: per frequency one run (FMU reset), handle acceleration
    ``amplitude cos(2 pi f t)`` along ``direction``; ``coupling`` of the palm as in
    :func:`~fingervib.cosim.master.simulate` (``"jacobi"``: libcosim's exchange).

    The lock-in window covers exactly P whole periods in N steps (the step is shortened to
    P/(f N) <= dt, so no leakage); windows follow each other until two consecutive estimates of
    all outputs agree within ``rtol`` of the largest (the transient has died out), and the last
    one is returned. ``converged`` is False where ``max_settle_s`` ran out first.
    """
    if direction not in AXES:
        raise ValueError(f"direction must be one of {AXES}")
    if coupling not in COUPLINGS:
        raise ValueError(f"coupling must be one of {COUPLINGS}, not {coupling!r}")
    freqs = np.asarray(freqs_hz, dtype=float)
    if np.any(freqs <= 0) or np.any(freqs >= 0.5 / dt):
        raise ValueError(f"frequencies must lie in (0, {0.5 / dt:g}) Hz (Nyquist of the step)")
    phasor = np.zeros(3, complex)
    phasor[AXES.index(direction)] = amplitude
    H = np.empty((freqs.size, len(fmu.outputs)), complex)
    settle = np.empty(freqs.size)
    conv = np.zeros(freqs.size, bool)
    for i, f in enumerate(freqs):
        _, N, dt_f = whole_period_window(f, dt, min_periods, min_window_s)
        src = SineHandle(f, phasor)
        if coupling == "jacobi":
            from fingervib.cosim.jacobi import FINGER, JacobiRun
            jr = JacobiRun(fmu, src, dt_f, parameters, *jacobi_wiring(fmu, src, palm, palm_to_fmu),
                           source_element="source")
            advance = lambda N, jr=jr: (lambda t, rec: (t, rec[FINGER], None))(*jr.advance(N))  # noqa: E731
        else:
            advance = _Run(fmu, src, parameters, palm, palm_to_fmu, dt_f).advance
        prev, t_run = None, 0.0
        while True:
            t, ys, _ = advance(N)
            est = whole_period_phasors(t, ys, f) / amplitude
            t_run += N * dt_f
            if prev is not None and np.max(np.abs(est - prev)) <= rtol * max(np.max(np.abs(est)), 1e-300):
                conv[i] = True
                break
            if t_run >= max_settle_s:
                break
            prev = est
        H[i] = est
        settle[i] = t_run - N * dt_f
    return FmuSteppedSineResult(freqs, direction, list(fmu.outputs), H, settle, conv)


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
