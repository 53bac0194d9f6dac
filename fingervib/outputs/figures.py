"""The figures a run draws, as PNG files: the paper's Figs. 4–6, the co-simulation check and
Bode plots. They only draw what they are given; matplotlib is imported when a figure is
drawn, never by the numerical packages, and the backend is left to matplotlib (it picks a
non-interactive one on a machine without a display; CI sets ``MPLBACKEND=Agg``)."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from fe_core.geometry import SEGMENTS
from fingervib.labels import grip_label


def _pyplot():
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path, dpi: int) -> Path:
    """The figure as PNG, written atomically (a killed run never leaves a truncated PNG) with
    the umask's mode (``fe_core.atomic``), then closed."""
    from fe_core.atomic import atomic_write
    try:
        return atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=dpi))
    finally:
        _pyplot().close(fig)


def plot_transmissibility(path: Path, curves: Mapping[float, tuple[np.ndarray, Mapping[str, np.ndarray]]],
                          title: str = "") -> Path:
    """One panel per segment (the paper's Fig. 6), one line per grip level."""
    plt = _pyplot()

    fig, axes = plt.subplots(1, 3, figsize=(13, 4), sharey=True)
    for ax, seg in zip(axes, SEGMENTS):
        for grip, (f, T) in sorted(curves.items()):
            ax.semilogx(f, T[seg], label=f"{grip_label(grip)} N")
        ax.set_title(seg)
        ax.set_xlabel("frequency (Hz)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("transmissibility |T| (eq. 7)")
    axes[0].legend()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _save(fig, path, 110)
    return path


def tet_plane_section(points: np.ndarray, tets: np.ndarray, z0: float):
    """Cut a tetrahedral mesh by the plane z = z0 (reference configuration).

    Returns ``(elements, polygons)``: the indices of the cut tetrahedra and, per element, the
    (k, 2) edge-parameter data ``[(a, b, t), ...]`` of its 3 or 4 section vertices x = x_a +
    t (x_b − x_a), ordered round the polygon, so any nodal field (e.g. the deformed positions)
    can be cut with the same section."""
    z = points[tets, 2] - z0                             # (E, 4)
    cut = np.nonzero((z.min(axis=1) < 0) & (z.max(axis=1) > 0))[0]
    edges = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    polys = []
    for e in cut:
        pts = []
        for i, j in edges:
            zi, zj = z[e, i], z[e, j]
            if (zi < 0) != (zj < 0):
                pts.append((tets[e, i], tets[e, j], zi / (zi - zj)))
        polys.append(pts)
    return cut, polys


def plot_strain_cross_section(path: Path, mesh, displacement_m: np.ndarray,
                              compressive_strain: np.ndarray, title: str,
                              handle_radius_m: float | None = None) -> Path:
    """The paper's Fig. 5: maximal compressive log strain (−LE_min, per element) on the central
    cross-section of the finger (the plane through its middle perpendicular to the handle
    axis, Fig. 1(A)'s view), drawn on the deformed configuration (mm)."""
    plt = _pyplot()
    from matplotlib.collections import PolyCollection

    pts = np.asarray(mesh.points, float)
    n = pts.shape[0]
    x = pts + np.asarray(displacement_m, float).reshape(-1, 3)[:n]   # P2/CCR vertex DOFs = nodes
    z0 = 0.5 * (pts[:, 2].min() + pts[:, 2].max())
    cut, polys = tet_plane_section(pts, np.asarray(mesh.tets), z0)
    verts = []
    for pl in polys:
        v = np.array([x[a] + t * (x[b] - x[a]) for a, b, t in pl])[:, :2] * 1e3
        c = v.mean(axis=0)
        verts.append(v[np.argsort(np.arctan2(v[:, 1] - c[1], v[:, 0] - c[0]))])
    vals = np.asarray(compressive_strain, float)[cut]
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    pc = PolyCollection(verts, array=vals, cmap="viridis", edgecolors="face", linewidths=0.2)
    pc.set_clim(0.0, max(float(vals.max(initial=0.0)), 1e-6))
    ax.add_collection(pc)
    if handle_radius_m:
        ax.add_patch(plt.Circle((0, 0), handle_radius_m * 1e3, fill=False, color="k", lw=1))
    ax.autoscale_view()
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    fig.colorbar(pc, ax=ax, label="maximal compressive log strain (−LE min)")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    _save(fig, path, 120)
    return Path(path)


def plot_contact_pressure(path: Path, contact_positions_m: np.ndarray, segment_ids: np.ndarray,
                          contact_pressure_Pa: np.ndarray, grip_N: float,
                          achieved_grip_N: float) -> Path:
    """The paper's Fig. 4: contact pressure on each segment, unrolled round the handle axis
    (angle) and along it (z, mm), one panel per segment (proximal, middle, distal)."""
    plt = _pyplot()
    x, seg_ids, p = contact_positions_m, segment_ids, np.asarray(contact_pressure_Pa)
    theta = np.degrees(np.arctan2(x[:, 1], x[:, 0]))
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    vmax = max(float(np.max(p, initial=0.0)), 1.0)
    for ax, (si, s) in zip(axes, enumerate(SEGMENTS[::-1])):  # proximal, middle, distal as Fig. 4
        k = seg_ids == SEGMENTS.index(s)
        sc = ax.scatter(theta[k], 1e3 * x[k, 2], c=p[k], s=18, cmap="viridis", vmin=0, vmax=vmax)
        ax.set_title(f"{s}: max {np.max(p[k], initial=0) / 1e3:.1f} kPa")
        ax.set_xlabel("angle around the handle axis (deg)")
        ax.set_ylabel("z along the handle (mm)")
    fig.colorbar(sc, ax=axes, label="contact pressure (Pa)")
    fig.suptitle(f"contact pressure at {grip_label(grip_N)} N grip "
                 f"(achieved {achieved_grip_N:.2f} N)")
    _save(fig, path, 110)
    return Path(path)


def plot_cosim(path: Path, sweeps: dict, entries: dict) -> Path:
    plt = _pyplot()

    fig, axes = plt.subplots(1, 3, figsize=(13, 4), sharey=True)
    for ax, s in zip(axes, SEGMENTS):
        for g, sw in sorted(sweeps.items()):
            line, = ax.semilogx(sw.freqs_Hz, sw.T[s], label=f"direct FE {grip_label(g)} N")
            e = entries[g]
            ax.semilogx(e["freqs_Hz"], e["T_cosim"][s], "o", color=line.get_color(),
                        label=f"co-sim FMU {grip_label(g)} N")
        ax.set_title(s)
        ax.set_xlabel("frequency (Hz)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("transmissibility |T|")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path, 110)


def bode_png(systems, path, freqs_hz: np.ndarray, title: str | None = None,
             labels: Sequence[str] | None = None) -> Path:
    """``control.bode_plot`` of SISO ``systems`` over ``freqs_hz`` (Hz axis), saved to
    ``path`` (PNG). Select the channel first, e.g. ``sys[out_index, in_index]``."""
    import control as ct
    plt = _pyplot()
    systems = [systems] if isinstance(systems, ct.LTI) else list(systems)
    omega = 2 * np.pi * np.asarray(freqs_hz, dtype=float)
    fig = plt.figure(figsize=(7, 6))
    # response data (control.frd) carries its own frequencies: passing omega too only warns
    data = all(isinstance(s, ct.FrequencyResponseData) for s in systems)
    ct.bode_plot(systems, *(() if data else (omega,)), Hz=True, dB=False, deg=True,
                 label=labels, wrap_phase=True, title=title or "Bode plot")
    path = Path(path)
    _save(fig, path, 110)
    return path


def assembled_bode_png(sys, path, freqs_hz=None, channels: Sequence[tuple[str, str]] | None = None,
             title: str | None = None) -> Path:
    """``control.bode_plot`` (via :func:`bode_png`) of handle acceleration → segment
    accelerations of an assembled system, saved as PNG. Default channels: each segment's
    acceleration along y per handle acceleration along y. The responses are evaluated by
    :func:`channel_responses` and handed to ``bode_plot`` as ``control.frd`` data."""
    import control as ct

    from fingervib.system_model import channel_responses
    freqs_hz = np.geomspace(10.0, 5000.0, 400) if freqs_hz is None else np.asarray(freqs_hz)
    channels = channels or [("handle_acc_y", f"{s}_acc_y") for s in SEGMENTS]
    G = channel_responses(sys, freqs_hz, channels)
    omega = 2 * np.pi * freqs_hz
    subs = [ct.frd(G[:, c], omega) for c in range(len(channels))]
    return bode_png(subs, path, freqs_hz, title=title or "FE finger ROM + palm/arm: handle → segment",
                 labels=[f"{o} / {i}" for i, o in channels])
