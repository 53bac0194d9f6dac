"""Benchmark: static grip preload (fe_core.preload) per grip level, optionally linearised.

    OPENBLAS_NUM_THREADS=1 python bench/bench_preload.py                      # coarse, 15/30/50 N
    python bench/bench_preload.py --preset default --grips 15 30 50
    python bench/bench_preload.py --preset coarse --harmonic --n-freq 60      # + resonance, peak T

Prints per grip: achieved grip, moment scale, max contact pressure per segment, max
compressive log strain, max joint rotation, Newton iterations / load steps / cutbacks and the
wall time (backend: PARDISO through fe_core.solvers when MKL loads). With ``--harmonic`` the
linearised model is swept on log-spaced frequencies 10–5000 Hz and the eq. 7 transmissibility
(excitation (1, 1, 1)) of each segment's dorsal point gives its resonance and peak. States are
saved to ``--out`` (npz) for reuse. The machine is shared: the load average is printed.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fe_core.mesh import MESH_PRESETS, cached_mesh  # noqa: E402
from fe_core.preload import GRIP_RANGE_N, GripPreloadError, preload_to_grips  # noqa: E402
from fe_core.solvers import resolve_backend  # noqa: E402
from fingervib.config import load_config  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="coarse", choices=sorted(MESH_PRESETS))
    ap.add_argument("--grips", type=float, nargs="+", default=[15.0, 30.0, 50.0])
    ap.add_argument("--harmonic", action="store_true")
    ap.add_argument("--grip-range", type=float, nargs=2, default=list(GRIP_RANGE_N),
                    help="accepted targets (N); the paper's [10, 60] by default, wider to map "
                         "the trends below 10 N")
    ap.add_argument("--n-freq", type=int, default=60)
    ap.add_argument("--soft-tissue-pressure", default=None, choices=["constant", "linear", "crouzeix_raviart"],
                    help="element pressure of the soft tissue (config grip.soft_tissue_pressure)")
    ap.add_argument("--config", default=None,
                    help="TOML laid over the embedded default (as fingervib --config)")
    ap.add_argument("--contact-nodes", default=None, choices=["vertices", "p2"],
                    help="skin contact nodes (config contact.nodes); the config's by default")
    ap.add_argument("--cache", default=".cache/bench_preload")
    ap.add_argument("--out", default=".cache/bench_preload")
    ap.add_argument("--newton-log", action="store_true",
                    help="log every Newton iteration (|R|, energy norm, line-search α)")
    args = ap.parse_args(argv)
    import logging
    logging.basicConfig(level=logging.INFO, format="%(relativeCreated)8.0f ms %(message)s")
    if args.newton_log:
        logging.getLogger("fe_core.nonlinear").setLevel(logging.DEBUG)

    cfg = load_config(args.config)
    mesh = cached_mesh(cfg.geometry, MESH_PRESETS[args.preset], args.cache)
    from dataclasses import replace

    from fingervib.stages import mesh as st_mesh
    from fingervib.stages import preload as st_preload
    pressure = args.soft_tissue_pressure or cfg.grip.soft_tissue_pressure
    cfg = replace(cfg, grip=replace(cfg.grip, soft_tissue_pressure=pressure),
                  contact=replace(cfg.contact, nodes=args.contact_nodes or cfg.contact.nodes))
    setup = st_preload.preload_setup(cfg, mesh)  # the config's materials, joints, palm, contact
    print(f"preset {args.preset}: {mesh.n_nodes} nodes, {mesh.n_tets} tets, "
          f"{setup.T.shape[1]} unknowns, {len(setup.problem.contact.X)} contact candidates, "
          f"backend {resolve_backend(setup.params.backend)}, soft-tissue pressure "
          f"{pressure}, contact nodes {cfg.contact.nodes}, HCT radius fraction "
          f"{cfg.geometry.hct_radius_fraction}, load {os.getloadavg()[0]:.2f}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []

    def level(G, st):
        """Called by the one flexion ramp as soon as grip level G is found (wall time is the
        ramp's time so far: the levels share it)."""
        st.save(out / f"preload_{args.preset}_{G:g}N.npz")
        row = {"G": G, "state": st}
        if args.harmonic:
            from fe_core.harmonic import resonance_and_peak, solve_harmonic, transmissibility
            from fe_core.linearise import linearise
            t1 = time.perf_counter()
            materials, palm, joints, contact = st_mesh.fe_params(cfg)
            lin = linearise(st, mesh, materials, palm, joints, contact)
            f = np.geomspace(10.0, 5000.0, args.n_freq)
            fr = solve_harmonic(lin, f, progress=False)
            T = {s: transmissibility(fr.point(s), np.ones(3)) for s in ("distal", "middle",
                                                                          "proximal")}
            row["res"] = {s: resonance_and_peak(f, T[s]) for s in T}
            row["T10"] = {s: float(T[s][0]) for s in T}
            row["t_harm"] = time.perf_counter() - t1
        rows.append(row)
        print(f"{G:5.1f} N done after {st.wall_time_s:.0f} s of ramp", flush=True)

    t0 = time.perf_counter()
    try:
        preload_to_grips(setup, args.grips, on_level=level, grip_range=tuple(args.grip_range))
    except GripPreloadError as exc:
        print(f"FAILED after {time.perf_counter() - t0:.0f} s: {exc.message}")
        last = getattr(exc, "last_preload_state", None)
        if last is not None:   # the last converged state, to restart a diagnosis from it
            path = out / (f"preload_{args.preset}_last_converged_"
                          f"{last.mean_flexion_rad:.4f}rad.npz")
            last.save(path)
            print(f"last converged state ({last.grip_force_N:.3f} N) saved to {path}")

    print()
    print(" target  grip_N  s_Nm    p_max distal/middle/proximal kPa   LE_max (d/m/p)        "
          "rot_rad  contact  Newton steps cutb  wall_s")
    for r in rows:
        st = r["state"]
        p = "/".join(f"{x / 1e3:.1f}" for x in st.max_contact_pressure_Pa)
        le = "/".join(f"{x:.2f}" for x in st.max_compressive_log_strain_per_segment)
        print(f"{r['G']:7.1f} {st.grip_force_N:7.2f} {st.moment_scale_Nm:7.4f}  {p:>30s}  "
              f"{st.max_compressive_log_strain:.3f} ({le})  {st.max_joint_rotation_rad:.4f}  "
              f"{st.n_in_contact:6d}  {st.newton_iterations:6d} {st.n_steps:5d} "
              f"{st.n_cutbacks:4d}  {st.wall_time_s:6.0f}")
    if args.harmonic:
        print("\n target  resonance Hz / peak T: distal, middle, proximal   (harmonic s)")
        for r in rows:
            txt = ", ".join(f"{fr_:.0f} Hz / {tp:.2f}" for fr_, tp in r["res"].values())
            t10 = "/".join(f"{v:.2f}" for v in r["T10"].values())
            print(f"{r['G']:7.1f}  {txt}   T(10 Hz) {t10}   ({r['t_harm']:.0f} s)")
    print(f"load average at end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
