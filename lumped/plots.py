"""Bode and transmissibility plots saved as PNG (matplotlib Agg backend: no display).

Both functions return the path written; they only draw, never compute model results
that are not already given to them (the ``control.bode_plot`` call evaluates the
frequency response of the systems passed in).
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")  # headless: plots are files, never windows
import control as ct  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def bode_png(systems: Sequence[ct.StateSpace] | ct.StateSpace, path, freqs_hz: np.ndarray,
             title: str | None = None, labels: Sequence[str] | None = None) -> Path:
    """``control.bode_plot`` of SISO ``systems`` over ``freqs_hz`` (Hz axis), saved to
    ``path`` (PNG). Select the channel first, e.g. ``sys[out_index, in_index]``."""
    systems = [systems] if isinstance(systems, ct.LTI) else list(systems)
    omega = 2 * np.pi * np.asarray(freqs_hz, dtype=float)
    fig = plt.figure(figsize=(7, 6))
    # response data (control.frd) carries its own frequencies: passing omega too only warns
    data = all(isinstance(s, ct.FrequencyResponseData) for s in systems)
    ct.bode_plot(systems, *(() if data else (omega,)), Hz=True, dB=False, deg=True,
                 label=labels, wrap_phase=True, title=title or "Bode plot")
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def transmissibility_png(freqs_hz: np.ndarray, curves: Mapping[str, np.ndarray], path,
                         title: str = "Transmissibility", ylabel: str = "|T|") -> Path:
    """Magnitude (log–log) and phase of complex ``curves`` against ``freqs_hz``, to PNG."""
    fig, (ax_m, ax_p) = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    for label, c in curves.items():
        c = np.asarray(c)
        ax_m.loglog(freqs_hz, np.abs(c), label=label)
        ax_p.semilogx(freqs_hz, np.degrees(np.angle(c)), label=label)
    ax_m.set_ylabel(ylabel)
    ax_p.set_ylabel("phase (deg)")
    ax_p.set_xlabel("frequency (Hz)")
    ax_m.set_title(title)
    ax_m.grid(True, which="both", alpha=0.3)
    ax_p.grid(True, which="both", alpha=0.3)
    ax_m.legend(fontsize="small")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
