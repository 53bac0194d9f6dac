"""Issue 20 item 1: the soft-tissue element of preloaded states, compared (P2–P0 against the
3-D Crouzeix–Raviart element, or any stored states of one preset).

    python bench/bench_soft_tissue_element.py --preset coarse STATE.npz [STATE.npz ...]
    python bench/bench_soft_tissue_element.py --preset coarse --sweep STATE.npz ...
    python bench/bench_soft_tissue_element.py --direct 60 450 24 --no-volumetric-damping ST.npz

Per state (``fe_core.preload.PreloadState`` files: a shipped one, or bench/bench_preload.py's
``--out``): its element (P2 / CCR, by the displacement's length), grip, soft-tissue det F range
at degree-4 points (``soft_tissue_det_F_range`` of summary.json) and how many soft elements
fall below 0.1 / 0.05 there, the peak compressive log strain and contact pressure per segment
(distal / middle / proximal), the covering compression, and the ramp's Newton iterations,
steps and wall time as recorded in the state. ``--sweep``: the linearisation about it
(``fe_core.linearise``) swept with the pipeline's reduced-basis sweep on the default config's
frequency grid: resonance and peak T per segment, and the sweep's wall time. The machine is
shared: the load average is printed with every timing.

Measured 2026-12-18, coarse preset (1037 nodes, 4216 tets), both ramps from rest with
bench/bench_preload.py in the same session (load 7–11, the two ramps partly overlapping; the
wall times are the ramp's time to reach each level). P2–P0: 23 234 unknowns; CCR
(``soft_tissue_pressure = "crouzeix_raviart"``): 72 350.

    elem  grip_N  detF_min  detF_max  <0.1 <0.05  LE d/m/p          p_max d/m/p kPa   cover_mm  Newton steps  wall_s
    p2     15.00     0.165     2.890     0     0  0.98/0.60/1.09    329/66/260           0.183     175    25     667
    p2     30.00    -0.073     3.335     3     1  1.22/1.56/1.32    735/151/502          0.410     208    37     840
    p2     50.15    -0.542     3.630     9     5  1.47/2.18/1.99    1281/293/787         0.713     251    52     982
    ccr    14.98     0.650     1.260     0     0  0.99/0.78/0.93    325/63/249           0.181     184    24    1728
    ccr    30.00     0.286     1.418     0     0  1.19/1.59/1.46    599/144/458          0.334     222    37    2145
    ccr    49.98     0.043     1.644     1     1  1.39/2.29/2.14    1182/295/693         0.658     279    53    2971

Reduced-basis sweep at 30 N (default config grid; resonance / peak T, distal, middle,
proximal): P2–P0 (shipped state, 20 022 DOF) 278 Hz / 2.47, 175 Hz / 3.89, 80 Hz / 2.53
(linearise 10 s, sweep 85 s, load 4.3); CCR (59 502 DOF) 321 Hz / 2.75, 116 Hz / 2.38,
85 Hz / 3.45 (linearise 91 s, sweep 485 s, load 10.9). Unloaded (linear, tied contact, 40
direct solves 20–1000 Hz) the two agree: P2–P0 34 / 60 / 44 Hz, CCR 32 / 59 / 47 Hz. The
CCR middle segment's T is flat (2.1–2.4 from 90 to 350 Hz) where P2–P0's peaks at 175 Hz.
The cause is the volumetric Rayleigh damping β K_vol (reference, 2 GPa bulk), not the
stiffness: linearised with ``rayleigh_volumetric=False`` (``--direct 60 450 24
--no-volumetric-damping``, load 9–12) the two
agree, peak T distal 2.44 / 2.46 at 121 / 132 Hz, middle 7.14 / 6.42 at 132 Hz, proximal
3.44 / 3.41 at 93 Hz (P2–P0 / CCR). A vibration about the compressed state is isochoric in the
current configuration, so it has reference dilatation, which β K_vol damps on every
constraint of the pressure space: four per element with P1disc, one with P0.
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


def state_row(mesh, st) -> dict:
    from fe_core.model import skfem_mesh
    from fe_core.preload import element_jacobian_range
    from fe_core.solid_element import element_of_size
    jmin, jmax = element_jacobian_range(mesh, st.displacement_m)
    names = np.asarray(mesh.group_names)[np.asarray(mesh.element_group)]
    soft = np.char.startswith(names.astype(str), "soft_")
    return {"element": element_of_size(skfem_mesh(mesh), np.size(st.displacement_m)),
            "grip": st.grip_force_N, "J": (float(jmin[soft].min()), float(jmax[soft].max())),
            "n01": int(np.sum(jmin[soft] < 0.1)), "n005": int(np.sum(jmin[soft] < 0.05)),
            "LE": st.max_compressive_log_strain_per_segment,
            "p": st.max_contact_pressure_Pa, "pen": st.max_penetration_m,
            "it": st.newton_iterations, "steps": st.n_steps, "wall": st.wall_time_s}


def direct_rows(mesh, st, cfg, band, rayleigh_volumetric) -> dict:
    """T per segment on ``band`` = (f_min, f_max, n) log-spaced direct solves."""
    from fe_core.geometry import SEGMENTS
    from fe_core.harmonic import solve_harmonic, transmissibility
    from fe_core.linearise import linearise
    from fingervib.stages import mesh as st_mesh
    materials, palm, joints, contact = st_mesh.fe_params(cfg)
    model = linearise(st, mesh, materials, palm, joints, contact,
                      rayleigh_volumetric=rayleigh_volumetric)
    f = np.geomspace(band[0], band[1], int(band[2]))
    fr = solve_harmonic(model, f, progress=False)
    e = np.asarray(cfg.excitation.direction, complex)
    return f, {s: transmissibility(fr.point(s), e) for s in SEGMENTS}


def sweep_row(mesh, st, cfg) -> dict:
    from fe_core.geometry import SEGMENTS
    from fe_core.linearise import linearise
    from fingervib.stages import mesh as st_mesh
    from fingervib.stages.sweep import frequency_grid, reduced_basis_sweep
    from fe_core.harmonic import transmissibility
    t0 = time.perf_counter()
    materials, palm, joints, contact = st_mesh.fe_params(cfg)
    model = linearise(st, mesh, materials, palm, joints, contact)
    t1 = time.perf_counter()
    freqs = frequency_grid(cfg)
    fr, (res, _), facts = reduced_basis_sweep(model, freqs, cfg)
    e = np.asarray(cfg.excitation.direction, complex)
    peak = {s: float(np.max(transmissibility(fr.point(s), e))) for s in SEGMENTS}
    return {"n_dof": model.n_dof, "res": res, "peak": peak, "t_lin": t1 - t0,
            "t_sweep": time.perf_counter() - t1, "load": os.getloadavg()[0],
            "rb_err": facts["validation"]["max_error_pct_of_peak_vs_direct"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("states", nargs="+")
    ap.add_argument("--preset", default="coarse")
    ap.add_argument("--cache", default=".cache/bench_preload", help="mesh cache")
    ap.add_argument("--sweep", action="store_true")
    ap.add_argument("--direct", type=float, nargs=3, metavar=("F_MIN", "F_MAX", "N"),
                    help="also print T per segment from N direct solves on this band")
    ap.add_argument("--no-volumetric-damping", action="store_true",
                    help="--direct: linearise with rayleigh_volumetric=False (β on K_dev only)")
    args = ap.parse_args(argv)
    from fe_core.mesh import MESH_PRESETS, cached_mesh
    from fe_core.preload import PreloadState
    from fingervib.config import load_config
    cfg = load_config(None)
    mesh = cached_mesh(cfg.geometry, MESH_PRESETS[args.preset], args.cache)
    print(f"preset {args.preset}: {mesh.n_nodes} nodes, {mesh.n_tets} tets, "
          f"load {os.getloadavg()[0]:.2f}")
    print("state                                   elem  grip_N  detF_min  detF_max  <0.1 <0.05"
          "  LE d/m/p          p_max d/m/p kPa       cover_mm  Newton steps  wall_s")
    for path in args.states:
        st = PreloadState.load(path)
        r = state_row(mesh, st)
        le = "/".join(f"{x:.2f}" for x in r["LE"])
        p = "/".join(f"{x / 1e3:.0f}" for x in r["p"])
        print(f"{Path(path).name[:38]:38s}  {r['element']:4s} {r['grip']:7.2f}  {r['J'][0]:8.3f}"
              f"  {r['J'][1]:8.3f}  {r['n01']:4d} {r['n005']:5d}  {le:16s}  {p:20s}  "
              f"{r['pen'] * 1e3:8.3f}  {r['it']:6d} {r['steps']:5d}  {r['wall']:6.0f}",
              flush=True)
        if args.sweep:
            s = sweep_row(mesh, st, cfg)
            txt = ", ".join(f"{s['res'][k]:.0f} Hz / {s['peak'][k]:.2f}" for k in s["res"])
            print(f"    RB sweep ({s['n_dof']} DOF): {txt}; linearise {s['t_lin']:.0f} s, "
                  f"sweep {s['t_sweep']:.0f} s, RB vs direct {s['rb_err']:.3f} % of peak, "
                  f"load {s['load']:.2f}", flush=True)
        if args.direct:
            f, T = direct_rows(mesh, st, cfg, args.direct, not args.no_volumetric_damping)
            print("    f_Hz     " + " ".join(f"{x:5.0f}" for x in f))
            for k, v in T.items():
                print(f"    {k:8s} " + " ".join(f"{x:5.2f}" for x in v), flush=True)
    print(f"load average at end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
