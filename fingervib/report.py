"""Writers of the pipeline's outputs: CSV, summary.json, PNG figures.

The file formats are contracts other tools rely on:

- ``transmissibility_<G>N.csv``: header ``frequency_Hz,T_distal,T_middle,T_proximal``.
- ``summary.json``: ``{"grip_levels": {"<G>": {"segments": {seg: {"resonance_Hz", "peak_T"}},
  ...}}, "mesh": {...}, "solver": {...}}``.
"""
from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Mapping

import numpy as np

from fingervib.cache import atomic_write_text

SEGMENTS = ("distal", "middle", "proximal")


def grip_label(grip_N: float) -> str:
    """'15' for 15.0, '32.5' for 32.5: the <G> of file names and summary keys."""
    return f"{grip_N:g}"


def transmissibility_csv_text(freqs_Hz: np.ndarray, T: Mapping[str, np.ndarray]) -> str:
    buf = io.StringIO()
    data = np.column_stack([freqs_Hz] + [np.asarray(T[s], float) for s in SEGMENTS])
    np.savetxt(buf, data, delimiter=",", fmt="%.9g",
               header="frequency_Hz," + ",".join(f"T_{s}" for s in SEGMENTS), comments="")
    return buf.getvalue()


def write_transmissibility_csv(out_dir: Path, grip_N: float, freqs_Hz, T) -> Path:
    path = Path(out_dir) / f"transmissibility_{grip_label(grip_N)}N.csv"
    atomic_write_text(path, transmissibility_csv_text(freqs_Hz, T))
    return path


def read_transmissibility_csv(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return data[:, 0], {s: data[:, i + 1] for i, s in enumerate(SEGMENTS)}


def merge_summary(path: Path, update: dict) -> dict:
    """Lay ``update`` over an existing summary.json (other grip levels stay), write atomically."""
    path = Path(path)
    old = json.loads(path.read_text()) if path.exists() else {}

    def merge(a, b):
        out = dict(a)
        for k, v in b.items():
            out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
        return out

    new = merge(old, update)
    atomic_write_text(path, json.dumps(new, indent=2, sort_keys=False) + "\n")
    return new


def plot_transmissibility(path: Path, curves: Mapping[float, tuple[np.ndarray, Mapping[str, np.ndarray]]],
                          title: str = "") -> Path:
    """One panel per segment (the paper's Fig. 6), one line per grip level."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    fig.savefig(path, dpi=110)
    plt.close(fig)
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
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    pts = np.asarray(mesh.points, float)
    n = pts.shape[0]
    x = pts + np.asarray(displacement_m, float).reshape(-1, 3)[:n]   # P2 vertex DOFs = nodes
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
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)
