"""Stage: the FMUs built from a ROM stack into ``--out`` (validated), and the check of the
native FMU against the pythonfmu one (which runs the reference stepper)."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from fingervib.cache import atomic_write_text
from fingervib.labels import grip_label
from fingervib.progress import log
from fmu_src import build


def fmu_stage(rom_stack_path, out_dir) -> Path:
    """Build ``FingerFE.fmu`` from the stack into ``out_dir`` and validate it with
    ``fmpy.validate_fmu`` (raises ``RuntimeError`` listing the problems)."""
    from fmpy.validation import validate_fmu
    path = build.build_fmu(rom_stack_path, out_dir)
    problems = validate_fmu(str(path))
    if problems:
        raise RuntimeError(f"{path} failed fmpy validation: {problems}")
    return Path(path)


def native_fmu_stage(rom_stack_path, out_dir) -> Path:
    """Build ``FingerFE_native.fmu`` (plain C) from the stack into ``out_dir`` and validate it
    like :func:`fmu_stage`. Raises ``build.BuildError`` without a C compiler."""
    from fmpy.validation import validate_fmu
    path = build.build_fmu(rom_stack_path, out_dir, native=True)
    problems = validate_fmu(str(path))
    if problems:
        raise RuntimeError(f"{path} failed fmpy validation: {problems}")
    return Path(path)


def compare_fmus(fmu_a, fmu_b, grips_N, n_steps: int = 2000, dt: float | None = None) -> dict:
    """Step two FMUs with the same inputs (a sum of sines in every input, 37–2900 Hz) at each
    grip and return, per grip, the largest output difference relative to that output's
    largest magnitude (in FMU a), plus the worst over all. Used to check the native FMU
    against the pythonfmu one, which runs the reference stepper."""
    from fingervib import cosim
    dt = dt or cosim.DEFAULT_DT
    out = {}
    with cosim.FingerFmu(fmu_a, "compare_a") as fa, cosim.FingerFmu(fmu_b, "compare_b") as fb:
        if fa.inputs != fb.inputs or fa.outputs != fb.outputs:
            raise RuntimeError(f"{fmu_a} and {fmu_b} have different variables")
        t = dt * np.arange(n_steps)
        freqs = np.geomspace(37.0, 2900.0, len(fa.inputs))
        U = np.sin(2 * np.pi * np.outer(t, freqs) + np.arange(len(freqs)))
        for g in grips_N:
            ys = []
            for f in (fa, fb):
                f.initialize({"grip_force_N_static": float(g)})
                y = np.empty((n_steps, len(f.outputs)))
                f.run_block(U, 0.0, dt, y)
                ys.append(y)
            scale = np.abs(ys[0]).max(axis=0)
            scale[scale == 0] = 1.0
            out[grip_label(g)] = float((np.abs(ys[1] - ys[0]) / scale).max())
    out["max"] = max(out.values())
    return out


def fmu_in_out(stack: Path, out: Path) -> Path:
    """Build and validate FingerFE.fmu in ``out`` unless the one there was built from ``stack``
    (a stamp file beside it records which stack)."""

    fmu, stamp = Path(out) / "FingerFE.fmu", Path(out) / "FingerFE.fmu.stack"
    if fmu.exists() and stamp.exists() and stamp.read_text() == stack.name:
        return fmu
    fmu = fmu_stage(stack, out)
    atomic_write_text(stamp, stack.name)
    return fmu


#: largest output difference (of each output's scale) the native FMU may show against the
#: pythonfmu one; measured: up to 8.1e-10 on the default finger ROMs (round-off of two expm's)
NATIVE_FMU_TOLERANCE = 1e-6


def native_fmu_in_out(stack: Path, out: Path, python_fmu: Path, grips) -> dict:
    """Build and validate FingerFE_native.fmu in ``out`` (unless the one there was built from
    ``stack``) and check it against the pythonfmu FMU at every grip level and midway between
    the first two. Returns the summary entry; without a C compiler the entry says so and
    nothing is built (the pythonfmu FMU is the one the run needs)."""
    from fmu_src.platforms import c_compiler

    fmu, stamp = Path(out) / "FingerFE_native.fmu", Path(out) / "FingerFE_native.fmu.check.json"
    if fmu.exists() and stamp.exists():
        try:
            entry = json.loads(stamp.read_text())
        except ValueError:
            entry = {}
        if entry.get("stack") == stack.name:
            return entry
    if c_compiler() is None:
        log("native FMU skipped: no C compiler (gcc) on this machine")
        return {"built": False, "reason": "no C compiler (gcc) found"}

    t0 = time.perf_counter()
    # The pythonfmu FMU is the run's product; a native FMU that cannot be built or that
    # disagrees with it is reported and left out, it does not fail the run.
    try:
        fmu = native_fmu_stage(stack, out)
    except (build.BuildError, RuntimeError) as exc:
        log(f"warning: native FMU not built: {exc}")
        return {"built": False, "reason": str(exc)}
    levels = sorted(float(g) for g in grips)
    check_grips = levels + ([0.5 * (levels[0] + levels[1])] if len(levels) > 1 else [])
    diff = compare_fmus(python_fmu, fmu, check_grips)
    if not diff["max"] <= NATIVE_FMU_TOLERANCE:
        fmu.unlink(missing_ok=True)
        reason = (f"FingerFE_native.fmu differed from {python_fmu.name} by {diff['max']:.3g} of an "
                  f"output's scale (limit {NATIVE_FMU_TOLERANCE:g}); it was deleted")
        log(f"warning: {reason}")
        return {"built": False, "reason": reason, "max_output_difference_vs_pythonfmu": diff}
    entry = {"built": True, "fmu": fmu.name, "stack": stack.name,
             "max_output_difference_vs_pythonfmu": diff,
             "check_steps": 2000, "wall_s": round(time.perf_counter() - t0, 2)}
    log(f"native FMU: {fmu} (vs pythonfmu over 2000 steps: max output difference "
        f"{diff['max']:.2g} of each output's scale)")
    atomic_write_text(stamp, json.dumps(entry, indent=1))
    return entry
