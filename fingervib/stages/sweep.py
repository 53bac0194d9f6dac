"""Stage: the steady-state harmonic sweep at one grip level (stage 2 of the paper), cached,
and the model it solves (the linearised preloaded finger or the linear tied-contact one)."""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from fe_core.geometry import SEGMENTS
from fingervib.cache import StageCache, stage_key
from fingervib.config import Config
from fingervib.labels import grip_label
from fingervib.progress import log
from fingervib.stages.mesh import fe_params, linear_model_stage
from fingervib.stages.preload import (distortion_summary, preload_inputs, preload_source,
                                      preload_stage, preload_summary, skin_overclosure_summary)


def frequency_grid(config: Config, n_points: int | None = None) -> np.ndarray:
    fc = config.frequency
    return np.geomspace(fc.f_min_Hz, fc.f_max_Hz, n_points or fc.n_points)


@dataclass(frozen=True)
class SweepResult:
    """A sweep at one grip level: eq. 7 transmissibility per segment and its peaks."""
    grip_N: float
    freqs_Hz: np.ndarray
    Y: np.ndarray  # (n_freq, p, 3) displacement per unit handle displacement
    output_names: tuple[str, ...]
    T: dict  # segment → (n_freq,)
    resonance_Hz: dict
    peak_T: dict
    nodal_fields: np.ndarray  # (3 segments, N nodes, 3 comps, 3 inputs) at each resonance
    meta: dict

    def arrays(self) -> dict[str, np.ndarray]:
        return {"freqs_Hz": self.freqs_Hz, "Y": self.Y, "nodal_fields": self.nodal_fields}


def model_inputs(config: Config, preset: str) -> dict:
    """What the FE model a sweep or a ROM solves depends on besides the mesh and the grip:
    materials, joints, palm/arm, element order and, with the preload on, everything the
    preloaded state depends on (``stages.preload_inputs.preload_inputs``, contact included). Not the
    frequencies, the excitation (T is formed from the stored responses per handle direction),
    the solver's backend or workers (where and how a solve runs, not what it gives), the shaker
    or the other grip levels asked for."""
    d = {"materials": dataclasses.asdict(config.materials),
         "joints": dataclasses.asdict(config.joints),
         "palm_arm": dataclasses.asdict(config.palm_arm),
         "element_order": int(config.mesh.get(preset).order),
         "preload": bool(config.grip.preload)}
    if config.grip.preload:
        d["preload_inputs"] = preload_inputs(config)
    return d


@dataclass(frozen=True)
class SweepInput:
    """Everything a sweep's result depends on; :meth:`key` is its cache key."""
    preset: str
    grip_N: float
    model: tuple            # the ModelRecipe key: ("preload", G) or ("linear-tied",)
    model_inputs: dict      # :func:`model_inputs`
    mesh_hash: str
    freqs_Hz: tuple
    solver: dict            # the method and, for an approximate one, its tolerance

    def key(self) -> str:
        return stage_key("sweep-2", dataclasses.asdict(self))


def sweep_input(config: Config, preset: str, grip_N: float, mesh, model_factory,
                n_points: int | None = None) -> SweepInput:
    return SweepInput(preset=preset, grip_N=float(grip_N),
                      model=tuple(getattr(model_factory, "key", ("grip", float(grip_N)))),
                      model_inputs=model_inputs(config, preset), mesh_hash=mesh.content_hash(),
                      freqs_Hz=tuple(float(f) for f in frequency_grid(config, n_points)),
                      solver=sweep_solver_inputs(config))


def sweep_solver_inputs(config: Config) -> dict:
    """The part of the solver settings a sweep's result depends on: the method and, for the
    reduced basis (whose error is certified for one excitation direction's T), its tolerance
    and that direction."""
    if config.solver.method == "reduced_basis":
        return {"method": "reduced_basis", "tolerance": float(config.solver.rb_tolerance),
                "excitation_direction": [float(x) for x in config.excitation.direction]}
    return {"method": "direct"}


#: Above this many DOF the sweep warns when it has to use SuperLU (the coarse preset, 21k,
#: stays quiet: its SuperLU run is slow but finishes).
SUPERLU_WARN_DOF = 30_000


def sweep_stage(config: Config, preset: str, grip_N: float, cache: StageCache, mesh,
                model_factory, n_points: int | None = None, progress: bool = True) -> SweepResult:
    """Harmonic sweep of the model at one grip level (``[solver] method``: the reduced basis,
    :func:`reduced_basis_sweep`, or one direct solve per frequency), then the fields at each
    segment's resonance (for the mode shapes and the location map). Cached; ``meta["computed_here"]``
    says whether this call computed it (False: the cache, or another process, had it)."""
    inputs = sweep_input(config, preset, grip_N, mesh, model_factory, n_points)
    key = inputs.key()
    hit = cache.load("sweep", key)
    if hit is not None:
        arrays, meta = hit
        return sweep_from_arrays(grip_N, arrays, {**meta, "computed_here": False}, config)
    # one process computes a key (study points on several workers share the cache): a waiter
    # finds the holder's entry when it gets the lock
    with cache.lock("sweep", key):
        hit = cache.load("sweep", key)
        if hit is not None:
            arrays, meta = hit
            return sweep_from_arrays(grip_N, arrays, {**meta, "computed_here": False}, config)
        arrays, meta = _compute_sweep(config, preset, grip_N, cache, mesh, model_factory,
                                      inputs, progress)
        cache.store("sweep", key, arrays, meta)
    return sweep_from_arrays(grip_N, arrays, {**meta, "computed_here": True}, config)


def _compute_sweep(config, preset, grip_N, cache, mesh, model_factory, inputs, progress):
    from fe_core.harmonic import resonance_and_peak, solve_harmonic, transmissibility
    from fe_core.model import nodal_displacements

    freqs = np.asarray(inputs.freqs_Hz)
    key = inputs.key()
    t0 = time.perf_counter()
    model = model_factory()
    t_model = time.perf_counter() - t0
    from fe_core.harmonic import default_workers
    from fe_core.solvers import resolve_backend
    workers = config.solver.workers or default_workers()
    if resolve_backend(config.solver.backend) == "superlu" and model.n_dof > SUPERLU_WARN_DOF:
        log(f"warning: solving {model.n_dof} DOF with SciPy SuperLU (MKL PARDISO not found): "
            f"one solve of the default preset (62k DOF) took 189 s and 10 GB per process on a "
            f"2-core machine, PARDISO 7.7 s and 1.9 GB; install the fast extra "
            f"(pip install \".[fast]\") for this preset")
    e = np.asarray(config.excitation.direction, complex)
    t_sweep = time.perf_counter()
    if inputs.solver["method"] == "reduced_basis":
        fr, fields, solver_facts = reduced_basis_sweep(model, freqs, config, progress)
        f_res = np.array([fields[0][s] for s in SEGMENTS])
        nodal = np.stack([nodal_displacements(model, fields[1][i]) for i in range(len(SEGMENTS))])
        factor_s_mean = None          # few factorisations: the basis build is the cost
    else:
        fr = solve_harmonic(model, freqs, backend=config.solver.backend, progress=progress,
                            workers=workers)
        peaks = {s: resonance_and_peak(freqs, transmissibility(fr.point(s), e)) for s in SEGMENTS}
        # Fields at the resonances: one extra solve each, on the exact resonant frequency.
        f_res = np.array([peaks[s][0] for s in SEGMENTS])
        ff = solve_harmonic(model, f_res, backend=config.solver.backend, progress=False,
                            field_freqs_Hz=f_res)
        nodal = np.stack([nodal_displacements(model, ff.fields[i])
                          for i in range(len(SEGMENTS))])
        factor_s_mean = float(fr.factor_time_s.mean())
        solver_facts = {"method": "direct", "factorisations": int(freqs.size + f_res.size)}
    meta = {"grip_N": float(grip_N), "preset": preset, "backend": fr.backend,
            "n_dof": int(fr.n_dof), "n_nodes": int(mesh.points.shape[0]),
            "n_tets": int(mesh.tets.shape[0]), "element_order": int(config.mesh.get(preset).order),
            "output_names": list(fr.output_names),
            "contact_model": model.meta.get("contact_model", "linear tied springs (no preload)"),
            "model_build_s": t_model, "sweep_s": round(time.perf_counter() - t_sweep, 3),
            "factor_s_mean": factor_s_mean, "n_freq": int(freqs.size),
            "workers": int(workers), "sweep_key": key, "sweep_solver": solver_facts}
    meta.update(model.meta.get("summary", {}))
    arrays = {"freqs_Hz": freqs, "Y": fr.Y, "nodal_fields": nodal}
    return arrays, meta


#: validation solves of a reduced-basis sweep: direct solves, one in each of this many shares
#: of the band, at the grid point where the estimate is largest away from the expansion points
#: (the basis interpolates those exactly)
RB_VALIDATION_POINTS = 3


def reduced_basis_sweep(model, freqs: np.ndarray, config: Config, progress: bool = False):
    """The sweep's responses from a greedy reduced basis (``fe_core.reduced_basis``), certified
    to ``solver.rb_tolerance`` (estimated max |ΔT| / peak T of any segment on a dense trial grid
    over the sweep's band), the fields at each segment's resonance from the same basis, and the
    error measured against ``RB_VALIDATION_POINTS`` fresh direct solves.

    Returns (FrequencyResponse, ({segment: resonance_Hz}, fields at those (3, n, m)), facts)."""
    from fe_core.harmonic import FrequencyResponse, resonance_and_peak, solve_harmonic, transmissibility
    from fe_core.reduced_basis import ReducedBasisSweep
    e = np.asarray(config.excitation.direction, complex)
    pos = freqs[freqs > 0]
    rb = ReducedBasisSweep(model, float(pos.min()), float(pos.max()),
                           tol=config.solver.rb_tolerance, backend=config.solver.backend,
                           excitation=tuple(config.excitation.direction),
                           progress=progress).reduce()
    try:
        Y = rb.solve(freqs)
        _, dT, peak = rb.transmissibility_estimate(freqs)
        names = tuple(model.output_names)
        fr = FrequencyResponse(freqs_Hz=freqs, Y=Y, input_names=tuple(model.input_names),
                               output_names=names, backend=rb.backend_name, n_dof=model.n_dof,
                               field_freqs_Hz=np.zeros(0), fields=None)
        T = {s: transmissibility(fr.point(s), e) for s in SEGMENTS}
        res = {s: resonance_and_peak(freqs, T[s])[0] for s in SEGMENTS}
        fields = rb.solve(np.array([res[s] for s in SEGMENTS]), fields=True)[1]
        est = (dT / peak).max(axis=1)                      # (n_freq,) estimated |ΔT| / peak
        exp_Hz = np.asarray(rb.expansion_Hz, float)
        far = np.array([np.min(np.abs(np.log(f / exp_Hz))) > 0.02 if f > 0 else False
                        for f in freqs])
        # one point per equal log-f share of the band, each where the estimate is largest
        bands = np.array_split(np.flatnonzero(far), RB_VALIDATION_POINTS)
        val = np.array([b[np.argmax(est[b])] for b in bands if b.size], int)
    finally:
        rb.free()
    direct = solve_harmonic(model, freqs[val], backend=config.solver.backend, progress=False)
    peaks_T = {s: float(np.max(T[s])) for s in SEGMENTS}
    err_pct = max(float(100 * np.max(np.abs(transmissibility(direct.point(s), e) - T[s][val])))
                  / peaks_T[s] for s in SEGMENTS)
    facts = {"method": "reduced_basis", "tolerance": config.solver.rb_tolerance,
             "factorisations": int(rb.n_factorisations) + int(val.size),
             "back_substitutions": int(rb.n_back_substitutions),
             "basis_size": int(rb.V.shape[1]), "estimator_basis_size": int(rb.W.shape[1]),
             "expansion_Hz": [round(float(f), 4) for f in exp_Hz],
             "converged": bool(rb.converged),
             "max_estimated_error_pct_of_peak": round(float(100 * est.max()), 5),
             "validation": {"freqs_Hz": [round(float(f), 4) for f in freqs[val]],
                            "estimated_error_pct_of_peak": [round(float(100 * x), 5)
                                                            for x in est[val]],
                            "max_error_pct_of_peak_vs_direct": round(err_pct, 5)}}
    return fr, (res, fields), facts


def sweep_from_arrays(grip_N, arrays, meta, config) -> SweepResult:
    from fe_core.harmonic import resonance_and_peak, transmissibility
    freqs, Y = arrays["freqs_Hz"], arrays["Y"]
    names = tuple(meta["output_names"])
    e = np.asarray(config.excitation.direction, complex)
    T, res, peak = {}, {}, {}
    for s in SEGMENTS:
        idx = [names.index(f"{s}_{c}") for c in "xyz"]
        T[s] = transmissibility(Y[:, idx, :], e)
        res[s], peak[s] = resonance_and_peak(freqs, T[s])
    return SweepResult(float(grip_N), freqs, Y, names, T, res, peak, arrays["nodal_fields"], meta)


@dataclass(frozen=True)
class ModelRecipe:
    """How to build the SecondOrderModel a sweep solves, and what identifies it in a cache key
    (the linear tied-contact model does not depend on the grip level, so its sweep is shared)."""
    key: tuple
    build: object  # () -> SecondOrderModel

    def __call__(self):
        return self.build()


def model_factory_for(config: Config, mesh, preset: str, grip_N: float,
                      cache: StageCache | None = None, preload: bool | None = None) -> ModelRecipe:
    """What the sweep solves at a grip level: the finger linearised about its preloaded state
    (``grip.preload = true``, the paper's procedure) or the linear tied-contact finger in the
    undeformed pose."""
    preload = config.grip.preload if preload is None else preload
    if not preload:
        return ModelRecipe(("linear-tied",), lambda: linear_model_stage(config, mesh, preset))
    if cache is None:
        raise ValueError("the preloaded model needs a cache for its preload state")
    from fe_core.linearise import linearise

    def build():
        state = preload_stage(config, mesh, preset, grip_N, cache,
                              also=tuple(config.grip.levels_N))
        materials, palm, joints, contact = fe_params(config)
        model = linearise(state, mesh, materials, palm, joints, contact)
        model.meta["contact_model"] = "linearised about the moment-driven preload (sticking contact)"
        model.meta.setdefault("summary", {}).update(preload_summary(state),
                                                    preload_source=preload_source(
                                                        config, mesh, preset, grip_N, cache),
                                                    **distortion_summary(mesh, state),
                                                    **skin_overclosure_summary(mesh, state))
        return model
    return ModelRecipe(("preload", float(grip_N)), build)


def sweeps_at_levels(config: Config, preset: str, grips, cache: StageCache, mesh, n_freq=None,
                     failed: dict | None = None) -> dict:
    """``{grip: SweepResult}`` at each grip level, one progress line each. With a ``failed``
    dict, a level that raises (e.g. an unreachable grip) is recorded there with its exception
    and the other levels go on; without one the first failure propagates."""
    sweeps = {}
    for g in grips:
        t0 = time.perf_counter()
        try:
            sw = sweep_stage(config, preset, g, cache, mesh,
                             model_factory_for(config, mesh, preset, g, cache), n_points=n_freq)
        except Exception as exc:
            if failed is None:
                raise
            failed[g] = exc
            log(f"sweep {grip_label(g)} N failed: {type(exc).__name__}: {exc}")
            continue
        sweeps[g] = sw
        log(f"sweep {grip_label(g)} N ({preset}, {sw.meta['n_dof']} DOF, {sw.meta['backend']}): "
            + ", ".join(f"{s} {sw.resonance_Hz[s]:.0f} Hz / {sw.peak_T[s]:.2f}" for s in SEGMENTS)
            + f"  [{time.perf_counter() - t0:.1f} s]")
    return sweeps
