"""Benchmark of the FE finger chain, in one run, both finger FMUs side by side:

- FMU step cost through fmpy's FMU2Slave (setReal + doStep + getReal per step via
  ``fingervib.cosim.FingerFmu``), µs/step, for FingerFE.fmu (pythonfmu) and
  FingerFE_native.fmu (plain C);
- co-simulation real-time factor: 1 s of simulated time at 20 kHz (``fingervib.cosim.simulate``),
  the handle-driven finger alone and coupled to the palm/arm block (MCP motion and force
  exchanged every step), simulated s per wall s (target >= 10);
- ROM vs direct cost per frequency: ROM frequency response (1000 frequencies) vs one direct
  PARDISO solve of the split finger.

    PYTHONPATH=. python bench/bench_system.py [--preset coarse] [--grip 30] [--cache-dir DIR]
                                              [--stack STACK.npz] [--master auto|python|native]

The ROM comes from ``fingervib.st_rom.rom_stage`` (cached; the first run builds it,
minutes). ``--stack`` times the FMUs of an existing multi-level ROM stack instead (e.g. the
one ``fingervib run`` left in ``$FINGERVIB_CACHE/rom/``), at every level and midway between the
first two, where the FMU steps two levels side by side. Each figure is the best of 5 repeats;
the machine's load is printed, since other processes on a 2-core machine change these numbers.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from fingervib import cosim, master_kernel, system_model as sm  # noqa: E402
from fingervib.stages import fmu as st_fmu  # noqa: E402
from fingervib.stages import rom as st_rom  # noqa: E402
from fingervib.cache import default_cache_dir  # noqa: E402
from fingervib.config import load_config  # noqa: E402
from fmu_src.platforms import c_compiler  # noqa: E402
from fmu_src.romdata import load_rom_stack  # noqa: E402

REPEATS = 5


def best_of(fn, repeats=REPEATS) -> float:
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def time_fmu(fmu_path: Path, grip: float, palm, steps: int) -> tuple[float, float, float]:
    """(µs per FingerFmu step, co-sim wall s open loop, co-sim wall s with the palm block)."""
    dt = cosim.DEFAULT_DT
    with cosim.FingerFmu(fmu_path, "bench") as fmu:
        fmu.initialize({"grip_force_N_static": grip})
        u = np.zeros(len(fmu.inputs))
        n = min(steps, 4000) if "native" not in fmu_path.name else steps

        def per_step():
            for k in range(n):
                u[1] = 0.01 * (k % 100)
                fmu.set_inputs(u)
                fmu.do_step(k * dt, dt)
                fmu.get_outputs()
        us = best_of(per_step, 3) / n * 1e6
        src = cosim.SineHandle(100.0, [0.0, 1.0, 0.0])
        par = {"grip_force_N_static": grip}
        slow = "native" not in fmu_path.name  # the pythonfmu FMU: one repeat is enough
        reps = 1 if slow else REPEATS
        open_s = best_of(lambda: cosim.simulate(fmu, src, steps * dt, dt, par), reps)
        palm_s = best_of(lambda: cosim.simulate(fmu, src, steps * dt, dt, par, palm=palm), reps)
    return us, open_s * 20000 / steps, palm_s * 20000 / steps


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="coarse", choices=("coarse", "default", "fine"))
    ap.add_argument("--grip", type=float, default=30.0)
    ap.add_argument("--cache-dir", type=Path, default=None)
    ap.add_argument("--stack", type=Path, default=None,
                    help="time the FMUs of this ROM stack (all levels + a midpoint)")
    ap.add_argument("--steps", type=int, default=20000, help="steps per co-simulation (20000 = 1 s)")
    ap.add_argument("--master", choices=master_kernel.MODES, default=None,
                    help="FINGERVIB_MASTER for this run (default: the environment's, else auto)")
    args = ap.parse_args(argv)
    if args.master:
        os.environ["FINGERVIB_MASTER"] = args.master
    kern = master_kernel.kernel()
    print(f"load average {os.getloadavg()}, OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}, "
          f"master loop: {'C (fingervib.master_kernel)' if kern is not None else 'Python'}"
          + (f" ({master_kernel.reason_unavailable()})" if master_kernel.reason_unavailable() else ""))
    cfg = load_config()
    cache_dir = args.cache_dir or default_cache_dir()
    t0 = time.perf_counter()
    rom, factory = st_rom.linear_rom_stage(cfg, args.preset, args.grip, cache_dir)
    print(f"ROM ({args.preset}, {args.grip:g} N, linear FE): {rom.n_states} states, {rom.n_solves} "
          f"direct solves, errors {rom.error_pct} (% of peak), obtained in "
          f"{time.perf_counter() - t0:.1f} s (built in {rom.meta.get('rom_seconds')} s when not cached)")

    palm = sm.palm_block(cfg)
    with tempfile.TemporaryDirectory(prefix="bench_system_") as tmp:
        if args.stack:
            stack_path = args.stack
            stack = load_rom_stack(stack_path)
            levels = [float(g) for g in stack.grip_levels_N]
            grips = levels + ([0.5 * (levels[0] + levels[1])] if len(levels) > 1 else [])
            states = {g: str(stack.A[j].shape[0]) for j, g in enumerate(levels)}
            if len(levels) > 1:  # the midpoint steps both neighbours
                states[grips[-1]] = f"{stack.A[0].shape[0]}+{stack.A[1].shape[0]}"
            print(f"FMUs of {stack_path}: levels {levels} N")
        else:
            stack_path = st_rom.rom_stack_file({args.grip: rom}, Path(tmp) / "stack.npz")
            grips, states = [args.grip], {args.grip: str(rom.n_states)}
        fmus = [st_fmu.fmu_stage(stack_path, tmp)]
        if c_compiler():
            fmus.append(st_fmu.native_fmu_stage(stack_path, tmp))
        else:
            print("no C compiler: FingerFE_native.fmu not measured")
        print(f"\n{'FMU':<22}{'grip N':>7}{'ROM states':>11}{'us/step':>9}"
              f"{'1 s open loop':>15}{'RT x':>7}{'1 s with palm':>15}{'RT x':>7}")
        for fmu_path in fmus:
            for g in grips:
                us, wall_open, wall_palm = time_fmu(fmu_path, g, palm, args.steps)
                print(f"{fmu_path.name:<22}{g:>7g}{states[g]:>11}{us:>9.1f}{wall_open:>13.3f} s"
                      f"{1 / wall_open:>7.1f}{wall_palm:>13.3f} s{1 / wall_palm:>7.1f}")
        print("(+12 integrator states in each FMU; 'RT x' = simulated s per wall s, target >= 10; "
              "us/step of the pythonfmu FMU over 4000 steps, its co-simulations timed once)")

    split = __import__("fe_core.split", fromlist=["x"]).split_finger_model(factory(), cfg.palm_arm.mass_kg)
    t1 = time.perf_counter()
    for f in (111.0, 555.0):
        split.response(f)
    t_direct = (time.perf_counter() - t1) / 2
    f = np.geomspace(1, 5000, 1000)
    t1 = time.perf_counter()
    rom.frequency_response(f)
    t_rom = (time.perf_counter() - t1) / f.size
    print(f"\ndirect solve of the split finger ({split.model.n_dof} DOF): {t_direct * 1e3:.0f} ms/frequency; "
          f"ROM: {t_rom * 1e6:.1f} µs/frequency; ratio {t_direct / t_rom:.0f}× (target >= 1000)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
