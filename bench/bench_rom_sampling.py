"""Benchmark: the finger ROM (``fingervib.system_model.build_finger_rom``) from direct samples
against reduced-basis samples, in one run, on the preloaded split finger.

    OPENBLAS_NUM_THREADS=1 python bench/bench_rom_sampling.py --preset coarse --grip 30
    python bench/bench_rom_sampling.py --preset default --grip 30 --methods reduced_basis

The model is the finger linearised about its preloaded state at ``--grip`` (the shipped state,
as ``fingervib.stages.sweep.model_factory_for`` builds it), cut at the MCP. Per method: wall
time, direct solves, factorisations (a direct solve is one), the basis size, the stated error
per band (``error_pct``: for the reduced basis the larger of the fresh-direct and the
reduced-basis-certified figures), the error against the method's own fresh direct validation
solves, and, for both, the error against ``--n-check`` further direct solves at frequencies
neither fit nor validation used (log-spaced 10–5000 Hz, off every sample): the same
independent reference for both ROMs. Errors are the ROM's measure (% of the peak of each
output's response to the handle's / the MCP's acceleration vector). The machine is shared:
the load average is printed with every time.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fe_core.rom import curve_peaks  # noqa: E402
from fe_core.split import split_finger_model  # noqa: E402
from fingervib import system_model as sm  # noqa: E402
from fingervib.cache import StageCache  # noqa: E402
from fingervib.config import load_config  # noqa: E402
from fingervib.stages.mesh import mesh_stage  # noqa: E402
from fingervib.stages.sweep import model_factory_for  # noqa: E402


def load() -> str:
    return "/".join(f"{x:.2f}" for x in os.getloadavg())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="coarse", choices=("coarse", "default", "fine"))
    ap.add_argument("--grip", type=float, default=30.0)
    ap.add_argument("--methods", nargs="+", default=["direct", "reduced_basis"])
    ap.add_argument("--n-check", type=int, default=12)
    ap.add_argument("--workers", type=int, default=0, help="0: the config's / one per core")
    ap.add_argument("--cache", default=os.environ.get("FINGERVIB_CACHE", ".cache/bench_rom"))
    args = ap.parse_args(argv)
    cfg = load_config()
    cache_dir = Path(args.cache)
    mesh = mesh_stage(cfg, args.preset, cache_dir)
    t0 = time.perf_counter()
    model = model_factory_for(cfg, mesh, args.preset, args.grip, StageCache(cache_dir))()
    split = split_finger_model(model, cfg.palm_arm.mass_kg)
    from fe_core.harmonic import default_workers
    workers = args.workers or cfg.solver.workers or default_workers()
    print(f"preset {args.preset}, grip {args.grip:g} N: split finger {split.model.n_dof} DOF, "
          f"model {time.perf_counter() - t0:.1f} s, {workers} workers; load {load()}", flush=True)
    roms = {}
    for method in args.methods:
        t = time.perf_counter()
        l0 = load()
        rom = sm.build_finger_rom(split, args.grip, cfg.solver.backend, method=method,
                                  rb_tolerance=cfg.solver.rb_tolerance, workers=workers)
        wall = time.perf_counter() - t
        split.release_solver()
        roms[method] = (rom, wall, l0, load())
        print(f"{method}: {wall:.1f} s; load {l0} -> {load()}", flush=True)

    # the independent reference: fresh direct solves off every sample of every ROM
    taken = np.unique(np.concatenate([np.r_[r.sample_freqs_hz, r.holdout_freqs_hz]
                                      for r, *_ in roms.values()]))
    f_chk = sm._fresh_frequencies(taken, args.n_check, shift=0.5)
    t = time.perf_counter()
    H = split.responses(f_chk, cfg.solver.backend, workers)
    split.release_solver()
    G_ref = sm.per_acceleration_direct(H, f_chk)
    print(f"{f_chk.size} check solves {time.perf_counter() - t:.1f} s", flush=True)
    print(f"\n{'preset':>8} {'grip':>4} {'method':>13} {'wall s':>7} {'load':>15} {'direct':>6} "
          f"{'fact.':>5} {'basis':>9} {'order':>5} {'stated % 10-1k/1-5k':>19} "
          f"{'own fresh':>11} {'RB-cert.':>11} {'indep. check':>12}")
    for method, (rom, wall, l0, l1) in roms.items():
        smp = rom.meta.get("sampling", {})
        val = rom.meta.get("validation", {})
        peaks = curve_peaks(sm.fmu_transfer(rom, np.geomspace(10.0, 5000.0, 600)),
                            sm.INPUT_GROUPS)
        chk = sm.fmu_errors_pct(sm.fmu_transfer(rom, f_chk), G_ref, f_chk,
                                np.maximum(peaks, curve_peaks(G_ref, sm.INPUT_GROUPS)))
        e = rom.error_pct
        own = val.get("error_pct", [None] * 3)
        rbc = val.get("reduced_basis_check", {})
        cert = ([a + b for a, b in zip(rbc["error_pct"], rbc["rb_estimate_pct"])]
                if rbc else None)
        fmt = lambda x: "-" if x is None else f"{x[1]:.2f}/{x[2]:.2f}"  # noqa: E731
        nd = rom.meta.get("n_direct_solves", rom.n_solves)
        nf = nd + (smp.get("factorisations", 0) if method == "reduced_basis" else 0)
        basis = (f"{smp.get('basis_size')}+{smp.get('estimator_basis_size')}"
                 if method == "reduced_basis" else "-")
        print(f"{args.preset:>8} {args.grip:4g} {method:>13} {wall:7.1f} {l0 + '→' + l1[:4]:>15} "
              f"{nd:6d} {nf:5d} {basis:>9} {rom.meta.get('fit_order', 0):5d} "
              f"{e['10_1000Hz']:9.2f}/{e['1_5kHz']:.2f}{'':>4} {fmt(own):>11} {fmt(cert):>11} "
              f"{chk[1]:7.2f}/{chk[2]:.2f}")
        if method == "reduced_basis":
            print(f"{'':>8} reduced basis: build {smp.get('build_s')} s, "
                  f"{smp.get('factorisations')} factorisations, {smp.get('back_substitutions')} "
                  f"back-substitutions, estimate {smp.get('max_estimated_error_pct_of_peak')} % "
                  f"of peak; expansion Hz {smp.get('expansion_hz')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
