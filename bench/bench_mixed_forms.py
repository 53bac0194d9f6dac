"""Issue 20 item 1: the soft tissue's mixed u–p pair chosen by measurement.

    python bench/bench_mixed_forms.py                       # coarse distal segment
    python bench/bench_mixed_forms.py --presets coarse default fine
    python bench/bench_mixed_forms.py --inf-sup 1 2 3       # β_h on clamped unit cubes

The problem is the independent check of shared/notes/measured-facts.md ("volumetric treatment
on the coarse distal segment"): the distal segment alone (bone, nail, HCT, soft tissue; linear,
undeformed, the project's conventions: long-term constants, Prony on the deviatoric part,
Rayleigh β on the whole long-term stiffness), every DOF of the DIP end face driven with a unit
displacement in y (dorsal, normal to the handle), |u| at the dorsal point at 1 kHz. DOLFINx
gave P2–P0 0.34, P2–P1disc 1.51, full integration 1.43; ``fe_core.assembly`` reproduces
them (0.3377 / 1.5140 / 1.4280, this script's ``assembly`` rows).

Measured 2026-12-18 (load avg 4–5; distal segment 1691 / 6102 / 9857 tets on the coarse /
default / fine presets). |u| dorsal (m per m of drive); u + p unknowns; "p jump": RMS jump of
the element-mean pressure across shared faces / RMS pressure (a checkerboard stays O(1));
"div/dev": RMS div u / RMS |dev ε| in the soft tissue at degree-4 points (dilatation left
free by the pressure space), coarse / default:

    pair          coarse u+p  |u|     default u+p  |u|     fine u+p     |u|     p jump c/d/f      div/dev c/d
    P2-P0           7944      0.3377   27750       0.3368   44484       0.3369   1.19/1.24/0.95    0.34/0.30
    P2-P1disc       7944      1.5140   27750       0.8043   44484       0.6268   1.65/1.67/1.67    9e-4/8e-4
    P2-full         7944      1.4280   27750       0.8344   44484       0.6528   -                 1e-3/8e-4
    P2+-P1disc     23715      0.3468   84309       0.3416  135723       0.3420   0.54/0.45/0.42    0.12/0.10
    P2-P1        7944+358     0.3364  27750+1058   0.3326  44484+1711   0.3333   0.43/0.33/0.31    0.25/0.23

Inf–sup (``--inf-sup 1 2 3 4``; unit cube clamped on x = 0, β_h = smallest singular value
of the discrete divergence in the H¹/L² norms), n = 1…4 (5, 6 where run):
P2-P0 0.665 0.312 0.230 0.185 0.153 0.130 (∝ h); P2-P1disc 0 (kernel modes from n = 1);
P2+-P1disc 0.469 0.370 0.349 0.342 0.338; P2-P1 0.604 0.565 0.562 0.562 0.561 0.561.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def distal_segment(fm):
    """(skfem MeshTet, element groups, drive nodes, dorsal node) of the distal segment."""
    from skfem import MeshTet
    from fe_core.geometry import SEGMENTS
    el = np.flatnonzero(fm.element_segment == SEGMENTS.index("distal"))
    tets = fm.tets[el]
    used = np.unique(tets)
    inv = -np.ones(fm.n_nodes, int)
    inv[used] = np.arange(len(used))
    sm = MeshTet(np.ascontiguousarray(fm.points[used].T), np.ascontiguousarray(inv[tets].T))
    return sm, fm.element_group[el], inv[fm.node_sets["end_dip_distal"]], \
        inv[fm.node_sets["dorsal_distal"]]


def solve_drive(Z, n_u, basis, drive_nodes, direction=(0.0, 1.0, 0.0), backend="auto"):
    """Unit prescribed displacement ``direction`` on every DOF of the drive face; returns the
    full solution (displacements, then pressures if any) and the relative residual."""
    from fe_core.assembly import dof_components, dofs_on_node_set
    from fe_core.solvers import factorize
    bd = dofs_on_node_set(basis, drive_nodes)
    comp = dof_components(basis)
    fr = np.setdiff1d(np.arange(Z.shape[0]), bd)
    ub = np.asarray(direction, float)[comp[bd]]
    Zc = Z.tocsc()
    rhs = -(Zc[fr][:, bd] @ ub)
    A = Zc[fr][:, fr].tocsc()
    fac = factorize(A, backend)
    x = fac.solve(rhs)
    for _ in range(3):  # iterative refinement: the saddle system mixes N/m and m² scales
        r = rhs - A @ x
        if np.linalg.norm(r) <= 1e-12 * np.linalg.norm(rhs):
            break
        x = x + fac.solve(r)
    u = np.zeros(Z.shape[0], complex)
    u[bd], u[fr] = ub, x
    res = np.linalg.norm(A @ x - rhs) / np.linalg.norm(rhs)
    return u, res


def segment_rows(fm, freq_hz, pairs, check_assembly):
    from fingervib.config import load_config
    from fe_core import mixed_forms as mf
    from fe_core.assembly import assemble
    mats = load_config().materials.as_dict()
    sm, eg, drive, dorsal = distal_segment(fm)
    names = fm.group_names
    used = {g: mats[g] for g in names if g in mats}
    soft = np.flatnonzero(np.asarray([names[g] for g in eg]) == "soft_distal")
    w = 2 * np.pi * freq_hz
    rows = []
    if check_assembly:
        for vol in ("mean", "p1disc", "full"):
            t0 = time.perf_counter()
            fe = assemble(sm, eg, names, used, order=2, volumetric=vol)
            Z = fe.stiffness(w) + 1j * w * fe.C_rayleigh - w * w * fe.M
            u, res = solve_drive(Z, fe.n_dof, fe.basis, drive)
            d = fe.node_dofs(dorsal)[0]
            rows.append((f"assembly '{vol}'", fe.n_dof, 0, abs(np.linalg.norm(u[d])), np.nan,
                         (np.nan, np.nan), res, time.perf_counter() - t0))
    for name in pairs:
        t0 = time.perf_counter()
        ops = mf.segment_operators(sm, eg, names, used, name)
        Z = ops.matrix(w)
        u, res = solve_drive(Z, ops.n_u, ops.basis, drive)
        d = ops.basis.nodal_dofs[:, dorsal[0]]
        pair = mf.PAIRS[name]
        if pair.pressure is None:
            jr = np.nan
        elif pair.continuous:
            jr = mf.pressure_jump_ratio(sm, pair, soft, p=u[ops.n_u:])
        else:
            jr = mf.pressure_jump_ratio(sm, pair, soft, u=u[:ops.n_u])
        dr = mf.dilatation_ratio(sm, pair, u[:ops.n_u], soft)
        rows.append((name, ops.n_u, ops.n_p, float(np.linalg.norm(u[d])), jr, dr, res,
                     time.perf_counter() - t0))
    return sm, rows


def cube_inf_sup(ns, pairs):
    from skfem import MeshTet
    from fe_core import mixed_forms as mf
    out = []
    for n in ns:
        m = MeshTet.init_tensor(*[np.linspace(0, 1, n + 1)] * 3)
        for name in pairs:
            pair = mf.PAIRS[name]
            from skfem import Basis
            b = Basis(m, pair.u_element(), intorder=2)
            clamped = b.get_dofs(lambda x: np.isclose(x[0], 0.0)).all()  # one face
            t0 = time.perf_counter()
            beta = mf.inf_sup_constant(m, pair, clamped, n_modes=3)
            out.append((n, m.t.shape[1], name, beta, time.perf_counter() - t0))
            print(f"cube n={n} ({m.t.shape[1]} tets) {name:11s} β_h = "
                  + ", ".join(f"{x:.3e}" for x in beta) + f"  ({out[-1][-1]:.1f} s)", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="*", default=["coarse"])
    ap.add_argument("--mesh-dir", type=Path, default=None,
                    help="folder of <preset>.npz FingerMesh files (else meshed in-process)")
    ap.add_argument("--freq", type=float, default=1000.0)
    ap.add_argument("--pairs", nargs="+",
                    default=["P2-P0", "P2-P1disc", "P2-full", "P2+-P1disc", "P2-P1"])
    ap.add_argument("--no-assembly-check", action="store_true")
    ap.add_argument("--inf-sup", type=int, nargs="*", default=[])
    args = ap.parse_args(argv)
    from fingervib.config import load_config
    from fe_core.mesh import FingerMesh, mesh_finger
    cfg = load_config()
    for preset in args.presets:
        path = args.mesh_dir / f"{preset}.npz" if args.mesh_dir else None
        fm = FingerMesh.load(path) if path and path.exists() else \
            mesh_finger(cfg.geometry, cfg.mesh.get(preset))
        sm, rows = segment_rows(fm, args.freq, args.pairs, not args.no_assembly_check)
        print(f"\n{preset}: distal segment {sm.t.shape[1]} tets, {sm.p.shape[1]} vertices; "
              f"unit y drive of the DIP face, {args.freq:g} Hz, load avg {os.getloadavg()[0]:.1f}")
        print(f"{'formulation':18s} {'u DOFs':>7s} {'p DOFs':>7s} {'|u| dorsal':>10s} "
              f"{'p jump':>7s} {'div/dev rms':>11s} {'div max':>8s} {'resid':>8s} {'s':>6s}")
        for r in rows:
            print(f"{r[0]:18s} {r[1]:7d} {r[2]:7d} {r[3]:10.4f} {r[4]:7.3f} {r[5][0]:11.2e} "
                  f"{r[5][1]:8.2e} {r[6]:8.1e} {r[7]:6.1f}", flush=True)
    if args.inf_sup:
        cube_inf_sup(args.inf_sup, [p for p in args.pairs if mf_has_pressure(p)])
    return 0


def mf_has_pressure(name):
    from fe_core import mixed_forms as mf
    return mf.PAIRS[name].pressure is not None


if __name__ == "__main__":
    sys.exit(main())
