"""The CLI verbs: each runs the stages it needs (``fingervib.stages``) and writes their
outputs (``fingervib.outputs``). ``fingervib.cli`` parses the arguments and dispatches here
by name (``fingervib build-fmu`` → :func:`build_fmu`)."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from fingervib.cache import StageCache, atomic_write_text, default_cache_dir
from fingervib.config import Config
from fingervib.errors import NotImplementedStage, SomeLevelsFailed
from fingervib.labels import grip_label
from fingervib.outputs.figures import assembled_bode_png, plot_cosim
from fingervib.outputs.manifest import OutputSet, run_identity, update_manifest
from fingervib.outputs.writers import write_preload_outputs, write_sweep_outputs
from fingervib.progress import log
from fingervib.stages.cosim_check import COSIM_CHECK_FREQS_HZ, cosim_entries
from fingervib.stages.fmu import fmu_in_out, native_fmu_in_out
from fingervib.stages.mesh import mesh_stage
from fingervib.stages.preload import preload_source, preload_stage, preload_summary
from fingervib.stages.rom import rom_sampling_summary, rom_stack_stage
from fingervib.stages.sweep import sweeps_at_levels


def _cache_dir(args) -> Path:
    return Path(args.cache_dir) if getattr(args, "cache_dir", None) else default_cache_dir()


def _cache_and_mesh(config: Config, args):
    """The stage cache of ``--cache-dir`` and the preset's mesh (every verb's first stage)."""
    return StageCache(_cache_dir(args)), mesh_stage(config, args.preset, _cache_dir(args))


def _grips(config: Config, args) -> list[float]:
    return list(args.grip) if getattr(args, "grip", None) else list(config.grip.levels_N)


def mesh(config: Config, args) -> int:
    from fingervib.outputs.vtu import write_mesh_vtu

    t0 = time.perf_counter()
    mesh = mesh_stage(config, args.preset, _cache_dir(args))
    with OutputSet(Path(args.out), run_identity("mesh", args.preset, config)) as outs:
        path = write_mesh_vtu(outs.path(f"finger_mesh_{args.preset}.vtu"), mesh)
        outs.record(path)
        outs.finish({"preset": args.preset,
                     "mesh": {"nodes": int(mesh.n_nodes), "tets": int(mesh.n_tets),
                              "min_quality": float(mesh.min_quality)}})
    log(f"mesh ({args.preset}): {mesh.points.shape[0]} nodes, {mesh.tets.shape[0]} tets, "
        f"worst quality {mesh.min_quality:.2f}, {time.perf_counter() - t0:.1f} s → {path}")
    return 0


def preload(config: Config, args) -> int:
    cache, mesh = _cache_and_mesh(config, args)
    entries = {}
    grips = _grips(config, args)
    states = {g: preload_stage(config, mesh, args.preset, g, cache, also=tuple(grips))
              for g in grips}  # every state first: the write phase only writes
    with OutputSet(Path(args.out), run_identity("preload", args.preset, config, grips)) as outs:
        for g, state in states.items():
            write_preload_outputs(outs, mesh, state, g, config)
            entries[grip_label(g)] = {**preload_summary(state), "preload_source": preload_source(
                config, mesh, args.preset, g, cache)}
        outs.finish({"preset": args.preset, "preload": entries})
    log(f"wrote {args.out}/summary.json, preload_<G>N.vtu, contact_pressure_<G>N.png, "
        "log_strain_<G>N.png")
    return 0


def sweep(config: Config, args) -> int:
    cache, mesh = _cache_and_mesh(config, args)
    failed = {}
    grips = _grips(config, args)
    n_freq = getattr(args, "n_freq", None)
    sweeps = sweeps_at_levels(config, args.preset, grips, cache, mesh,
                              n_freq=n_freq, failed=failed)
    if not sweeps:
        raise next(iter(failed.values()))
    vtu = not getattr(args, "no_vtu", False)
    states = {g: preload_stage(config, mesh, args.preset, g, cache) for g in sweeps} \
        if config.grip.preload and vtu else {}  # cached by the sweep's preload stage
    identity = run_identity("sweep", args.preset, config, grips,
                            n_freq or config.frequency.n_points)
    with OutputSet(Path(args.out), identity) as outs:
        summary = write_sweep_outputs(outs, mesh, sweeps, config, args.preset, vtu=vtu)
        outs.progress(summary)  # kept in summary.partial.json if the rest is interrupted
        for g, state in states.items():  # the deformed states
            write_preload_outputs(outs, mesh, state, g, config)
        if failed:
            summary["failed_grip_levels"] = {grip_label(g): f"{type(e).__name__}: {e}"
                                             for g, e in failed.items()}
        outs.finish(summary)
    log(f"wrote {args.out}/summary.json, transmissibility_*N.csv, transmissibility.png")
    if failed:
        first = next(iter(failed.values()))
        raise SomeLevelsFailed(f"{len(failed)} grip level(s) failed "
                          f"({', '.join(grip_label(g) for g in failed)} N; the others are "
                          f"written): {first}") from first
    return 0


def calibrate(config, args):
    raise NotImplementedStage("calibration against the paper's results is not implemented yet")


def report(config: Config, args) -> int:
    """Redraw the transmissibility figure from the CSVs of a previous ``--out`` directory."""
    from fingervib.outputs.report import redraw_transmissibility
    png, n = redraw_transmissibility(Path(args.out))
    update_manifest(Path(args.out), png)  # the run's summary.json lists the new figure
    log(f"redrew {png} from {n} CSV file(s)")
    return 0


def exposure(config: Config, args) -> int:
    """a_hw of a handle spectrum at each segment, through an earlier run's curves."""
    import json

    from fingervib.exposure import exposure_from_run
    result = exposure_from_run(args.from_dir, args.spectrum,
                               unity_below_range=args.unity_below_range)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "exposure.json", json.dumps(result, indent=2) + "\n")
    update_manifest(out, out / "exposure.json")  # a run's --out: its manifest lists it
    log(f"handle a_hw {result['spectrum']['handle_a_hw_m_s2']:.4g} m/s² "
        f"({result['spectrum']['kind']})")
    for g, segs in result["grip_levels"].items():
        log(f"{g} N: " + ", ".join(f"{s} a_hw {v['a_hw_m_s2']:.4g} m/s² (×{v['ratio']:.3f})"
                                   for s, v in segs.items()))
    log(f"wrote {out / 'exposure.json'}")
    return 0


def study(config: Config, args) -> int:
    """A design study on Dask (``fingervib.study``): validate every point, run or resume them,
    write the table and the figures."""
    from fingervib.errors import SomePointsFailed
    from fingervib.study.runner import run_study
    from fingervib.study.spec import load_study_spec

    # every point validated before any run
    spec = load_study_spec(args.spec, args.config, preset=getattr(args, "preset", None))
    log(f"study {args.spec}: {len(spec.points)} point(s), {len(spec.unique_points())} distinct"
        f" (preset {spec.preset}); varied: {', '.join(spec.varied) or '-'}")
    res = run_study(spec, Path(args.out), _cache_dir(args), scheduler=args.scheduler,
                    workers=args.workers)
    log(f"study: wrote {args.out}/" + ", ".join(res["files"])
        + f" ({len(res['rows'])} rows) in {res['wall_s']:.1f} s")
    if res["failed"]:
        for pid, why in res["failed"].items():
            log(f"study: point {pid} failed: {why}")
        raise SomePointsFailed(f"{len(res['failed'])} of {len(spec.unique_points())} point(s) "
                               f"failed (their rows say why; the others are written)")
    return 0


def build_fmu(config: Config, args) -> int:
    cache, mesh = _cache_and_mesh(config, args)
    grips = list(config.grip.levels_N)
    _, stack = rom_stack_stage(config, args.preset, grips, cache, mesh)
    with OutputSet(Path(args.out), run_identity("build-fmu", args.preset, config, grips)) as outs:
        fmu = fmu_in_out(stack, outs.out)
        log(f"built and validated {fmu} (ROM stack {stack})")
        native = native_fmu_in_out(stack, outs.out, fmu, grips)
        _record_fmus(outs)
        outs.finish({"preset": args.preset, "fmu": fmu.name, "fmu_native": native})
    return 0


#: the FMUs and their stamps (``stages.fmu``), recorded in the manifest where they exist
FMU_FILES = ("FingerFE.fmu", "FingerFE.fmu.stack", "FingerFE_native.fmu",
             "FingerFE_native.fmu.check.json")


def _record_fmus(outs) -> None:
    outs.record(*(outs.path(n) for n in FMU_FILES if outs.path(n).exists()))


def cosim(config: Config, args) -> int:
    cache, mesh = _cache_and_mesh(config, args)
    grips = list(config.grip.levels_N)
    sweeps = sweeps_at_levels(config, args.preset, grips, cache, mesh)
    roms, stack = rom_stack_stage(config, args.preset, grips, cache, mesh)
    with OutputSet(Path(args.out), run_identity("cosim", args.preset, config, grips)) as outs:
        fmu = fmu_in_out(stack, outs.out)
        entries = cosim_entries(config, fmu, sweeps, np.asarray(COSIM_CHECK_FREQS_HZ), roms,
                                cache, stack.stem)
        outs.record(plot_cosim(outs.path("cosim_vs_direct.png"), sweeps, entries))
        _record_fmus(outs)
        outs.finish({"preset": args.preset,
                     "cosim": {grip_label(g): e for g, e in entries.items()}})
    return 0


def run(config: Config, args) -> int:
    """The main job: mesh → (preload) → sweeps → ROMs → FMU → co-simulation check."""
    from fingervib import system_model as sm

    t_start = time.perf_counter()
    cache, mesh = _cache_and_mesh(config, args)
    out = Path(args.out)
    log(f"mesh ({args.preset}): {mesh.n_nodes} nodes, {mesh.n_tets} tets")
    grips = list(config.grip.levels_N)
    sweeps = sweeps_at_levels(config, args.preset, grips, cache, mesh)
    identity = run_identity("run", args.preset, config, grips, config.frequency.n_points)
    with OutputSet(out, identity) as outs:
        # each finished stage's summary entries go to summary.partial.json at once: a run
        # interrupted (or failing) in a later stage leaves them beside their files
        outs.progress(write_sweep_outputs(outs, mesh, sweeps, config, args.preset))
        roms, stack = rom_stack_stage(config, args.preset, grips, cache, mesh)
        outs.progress({"rom": {grip_label(g): _rom_entry(r) for g, r in roms.items()}})
        fmu = fmu_in_out(stack, out)
        log(f"FMU: {fmu}")
        native = native_fmu_in_out(stack, out, fmu, grips)
        _record_fmus(outs)
        outs.progress({"fmu": str(fmu.name), "fmu_native": native})
        # every grip level: the preloaded levels are different models (~10 s per level)
        entries = cosim_entries(config, fmu, sweeps, np.asarray(COSIM_CHECK_FREQS_HZ), roms,
                                cache, stack.stem)
        outs.record(plot_cosim(out / "cosim_vs_direct.png", {g: sweeps[g] for g in entries},
                               entries))
        outs.progress({"cosim": {grip_label(g): e for g, e in entries.items()}})
        bode, stamp = out / "bode_assembled.png", out / "bode_assembled.png.stack"
        if not (bode.exists() and stamp.exists() and stamp.read_text() == stack.name):
            # control.bode_plot of the ~450-state interconnection takes ~12 s: redraw only
            # when the ROM stack changed
            sys_ = sm.assembled_statespace(roms[grips[0]], config)  # the FE model's palm links
            assembled_bode_png(
                sys_, bode,
                title=f"ROM {grip_label(grips[0])} N + palm/arm (python-control interconnect)")
            atomic_write_text(stamp, stack.name)
        outs.record(bode, stamp)
        outs.finish({"run_wall_s": round(time.perf_counter() - t_start, 1)})  # + progress()
    log(f"done in {time.perf_counter() - t_start:.0f} s → {out}/summary.json")
    return 0


def _rom_entry(r) -> dict:
    """``summary.json``'s ``rom`` entry of one grip level."""
    return {"n_states": int(r.n_states), "n_solves": int(r.n_solves), **rom_sampling_summary(r),
            "error_pct_of_peak": {k: (None if v != v else round(float(v), 4))
                                  for k, v in r.error_pct.items()},
            "converged": bool(r.converged)}
