"""Stage: the moment-driven static grip (stage 1 of the paper) per grip level, cached.

A state's cache key is everything it depends on (:func:`preload_inputs`, the preset, the grip
target and the mesh's content hash), and the shipped states are named by the same key, so
changing anything the preload depends on never serves a stale state. A level the ramp cannot
reach is recorded beside its cache entry (``*.unreachable.json``)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from fe_core.geometry import SEGMENTS
from fingervib.cache import StageCache, atomic_write_text, key_lock
from fingervib.errors import CacheCorruptError
from fingervib.config import Config
from fingervib.labels import grip_label
from fingervib.progress import log
from fingervib.stages.preload_inputs import (equilibrium_accepted, preload_inputs,
                                             preload_path, preload_setup, record_inputs)
from fingervib.stages.shipped import (read_preload_source, serve_shipped_preload,
                                      shipped_preload_path, source_path)


def preload_source(config: Config, mesh, preset: str, grip_N: float, cache: StageCache) -> dict:
    """Where the cached state of a grip level came from (``stages.shipped.read_preload_source``)."""
    return read_preload_source(preload_path(config, mesh, preset, grip_N, cache))


def load_preload(path):
    from fe_core.preload import PreloadState
    try:
        return PreloadState.load(path)
    except Exception as exc:  # never return a state we cannot trust
        raise CacheCorruptError(f"preload cache {path} cannot be read ({exc}); delete it to "
                                f"recompute this grip level — other levels are untouched") from None


def preload_stage(config: Config, mesh, preset: str, grip_N: float, cache: StageCache,
                  also: tuple = ()):
    """The moment-driven static grip at ``grip_N`` (stage 1 of the paper), cached per grip level
    under a hash of everything it depends on.

    ``also``: other grip levels to compute in the same flexion ramp if they are not cached yet
    (``fe_core.preload.preload_to_grips``: one ramp serves every level, and each level's state
    does not depend on which others were asked for). Each level is saved as soon as the ramp
    has it; a failure leaves other levels' entries alone, and the requested level is returned
    if the ramp found it before another level failed.

    A level the ramp cannot reach (``GripNotReachedError``: the grip peaks below it, or the
    flexion cap) is recorded beside the cache entry (``.unreachable.json``) with the reason, so
    the next request fails at once instead of repeating a long ramp; delete it to retry.
    """
    path = preload_path(config, mesh, preset, grip_N, cache)
    if path.exists():
        state = checked_cached_preload(config, mesh, grip_N, path)
        if state is not None:
            return state
    # one ramp per level across processes (study points on several workers share the cache):
    # a waiter finds the holder's state when it gets the lock
    with key_lock(cache.root, f"preload-{path.stem}"):
        return _preload_stage(config, mesh, preset, grip_N, cache, also, path)


def _preload_stage(config, mesh, preset, grip_N, cache, also, path):
    from fe_core.preload import GripNotReachedError, preload_to_grips

    if path.exists():    # another process computed it while we waited for the lock
        state = checked_cached_preload(config, mesh, grip_N, path)
        if state is not None:
            return state
    raise_if_unreachable(path, grip_N)
    setup = None
    if config.grip.shipped_states:       # shipped states of the missing levels first
        # the requested level alone if it ships (each served state costs an equilibrium
        # check; the other levels matter only to a ramp, which then is not needed)
        want = ({float(grip_N)} if shipped_preload_path(preset, path).exists()
                else {float(grip_N)} | {float(x) for x in also})
        paths = {g: preload_path(config, mesh, preset, g, cache) for g in sorted(want)}
        shipped = {g: p for g, p in paths.items()
                   if not p.exists() and shipped_preload_path(preset, p).exists()}
        if shipped:
            setup = preload_setup(config, mesh)
            for g, p in shipped.items():
                if serve_shipped_preload(preset, p, g, setup) is not None:
                    atomic_write_text(source_path(p), json.dumps(record_inputs(
                        read_preload_source(p), config, preset, g, mesh), indent=1))
                    _checked_this_process.add(_file_identity(p))
        if path.exists():
            return load_preload(path)
    if config.grip.continuation:   # from the nearest stored state of other parameters
        from fingervib.stages.continuation import continued_state
        found = continued_state(config, mesh, preset, grip_N, cache)
        if found is not None:
            state, source = found
            path.parent.mkdir(parents=True, exist_ok=True)
            state.save(path)
            record_computed_check(path, setup or preload_setup(config, mesh), state,
                                  record_inputs(source, config, preset, grip_N, mesh))
            log(f"preload {grip_label(grip_N)} N: continued, grip {state.grip_force_N:.3f} N, "
                f"max compressive log strain {state.max_compressive_log_strain:.3f}, "
                f"{state.newton_iterations} Newton iterations, {state.wall_time_s:.0f} s")
            return state
    levels = sorted({float(grip_N)} | {float(g) for g in also
                                       if not preload_path(config, mesh, preset, g,
                                                            cache).exists()
                                       and not unreachable_path(preload_path(
                                           config, mesh, preset, g, cache)).exists()})
    log(f"preload {', '.join(grip_label(g) for g in levels)} N ({preset}, one flexion ramp) ...")
    setup = setup or preload_setup(config, mesh)
    stored = {}

    def store(g, state):
        p = preload_path(config, mesh, preset, g, cache)
        p.parent.mkdir(parents=True, exist_ok=True)
        state.save(p)
        record_computed_check(p, setup, state, record_inputs({}, config, preset, g, mesh))
        stored[float(g)] = state
        log(f"preload {grip_label(g)} N: grip {state.grip_force_N:.3f} N, max pressure "
            + "/".join(f"{x / 1e3:.1f}" for x in state.max_contact_pressure_Pa)
            + f" kPa, max compressive log strain {state.max_compressive_log_strain:.3f}, "
            f"{state.newton_iterations} Newton iterations, {state.wall_time_s:.0f} s")
        if state.max_penetration_m > state.penetration_tol_m:
            log(f"preload {grip_label(g)} N: warning: the covering is compressed "
                f"{state.max_penetration_m * 1e3:.3f} mm, beyond the "
                f"{state.penetration_tol_m * 1e3:.3f} mm range of its linear layer law")

    try:
        states = preload_to_grips(setup, levels, on_level=store)
    except Exception as exc:
        if isinstance(exc, GripNotReachedError):   # remember it: a rerun would end the same
            for g in levels:
                if g not in stored:
                    atomic_write_text(
                        unreachable_path(preload_path(config, mesh, preset, g, cache)),
                        json.dumps({"grip_N": g, "reason": str(exc)}, indent=1))
        if float(grip_N) in stored:  # another level failed after this one was found
            log(f"preload: {type(exc).__name__}: {exc}")
            return stored[float(grip_N)]
        raise
    return states[levels.index(float(grip_N))]


#: cache entries whose equilibrium this process has checked: (path, mtime_ns, size)
_checked_this_process: set = set()


def _file_identity(path: Path) -> tuple:
    st = Path(path).stat()
    return (str(path), st.st_mtime_ns, st.st_size)


def refused_path(preload_path: Path) -> Path:
    """Where a cached state that is no longer an equilibrium of the installed code is kept
    (not deleted: it is what the previous code computed, for comparison)."""
    return preload_path.with_suffix(".refused.npz")


def checked_cached_preload(config: Config, mesh, grip_N: float, path: Path):
    """The cached state at ``path`` if it is an equilibrium of the *installed* code, else None.

    Checked once per process and cache file (``fe_core.preload.equilibrium_check``: one
    residual evaluation, the residual within Newton's acceptance or the residual the state had
    when it was computed, and the grip within the root search's tolerance); the check is
    recorded in the entry's ``*.source.json`` (``preload_source`` in summary.json). A state
    failing it (the code, e.g. a material law, changed under the same cache key) is moved
    aside to ``*.refused.npz`` with a one-line reason, and None is returned: the caller then
    serves the shipped state (checked the same way) or ramps."""
    ident = _file_identity(path)
    state = load_preload(path)
    if ident in _checked_this_process:
        return state
    from fe_core.preload import equilibrium_check
    try:
        chk = equilibrium_check(preload_setup(config, mesh), state)
    except ValueError as exc:    # another mesh, contact model or number of unknowns
        return _refuse(path, grip_N, str(exc))
    source = read_preload_source(path)
    ok, accepted, rtol = equilibrium_accepted(chk, source, grip_N)
    if not ok:
        return _refuse(path, grip_N, f"not an equilibrium of the installed code (residual "
                       f"{chk['residual_N']:.3g} N, accepted ≤ {accepted:.3g} N; grip "
                       f"{chk['grip_force_N']:.4f} N, target within {rtol:.1%})")
    source["check"] = {"at": _utc_now(), "residual_N": chk["residual_N"],
                       "accepted_N": accepted, "grip_force_N": chk["grip_force_N"],
                       "code": preload_inputs(config)["code"]}
    atomic_write_text(source_path(path), json.dumps(source, indent=1))
    _checked_this_process.add(ident)
    return state


def _refuse(path: Path, grip_N: float, reason: str):
    dst = refused_path(path)
    path.replace(dst)
    source_path(path).unlink(missing_ok=True)
    log(f"preload {grip_label(grip_N)} N: the cached state is {reason}; kept as {dst.name}, "
        "not used")
    return None


def forget_checks() -> None:
    """Forget which cache entries this process has checked (what a new process starts with)."""
    _checked_this_process.clear()


def record_computed_check(path: Path, setup, state, extra: dict | None = None) -> None:
    """Record a just-computed state's own residual beside its cache entry (the reference
    :func:`checked_cached_preload` compares later uses with), with ``extra`` (what it was
    computed from: ``stages.continuation.record_inputs``)."""
    from fe_core.preload import equilibrium_check
    chk = equilibrium_check(setup, state)
    record = {"source": "computed", **(extra or {}), "computed_residual_N": chk["residual_N"],
              "check": {"at": _utc_now(), "residual_N": chk["residual_N"],
                        "accepted_N": max(chk["tolerance_N"], chk["residual_N"]),
                        "grip_force_N": chk["grip_force_N"]}}
    atomic_write_text(source_path(path), json.dumps(record, indent=1))
    _checked_this_process.add(_file_identity(path))


def _utc_now() -> str:
    import datetime
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def unreachable_path(preload_path: Path) -> Path:
    return preload_path.with_suffix(".unreachable.json")


def raise_if_unreachable(path: Path, grip_N: float) -> None:
    from fe_core.preload import GripNotReachedError
    marker = unreachable_path(path)
    if marker.exists():
        try:
            reason = json.loads(marker.read_text())["reason"]
        except Exception:
            reason = "(unreadable record)"
        raise GripNotReachedError(f"{reason} [recorded in {marker}; delete it to retry]",
                                  [], None, None)


def preload_summary(state) -> dict:
    return {"grip_force_N": round(float(state.grip_force_N), 4),
            "max_contact_pressure_Pa": dict(zip(SEGMENTS, (round(float(p), 1) for p in
                                                           state.max_contact_pressure_Pa))),
            "max_compressive_log_strain": round(float(state.max_compressive_log_strain), 4),
            "max_compressive_log_strain_per_segment": dict(zip(SEGMENTS, (
                round(float(x), 4) for x in state.max_compressive_log_strain_per_segment))),
            "newton_iterations": int(state.newton_iterations), "load_steps": int(state.n_steps),
            "cutbacks": int(state.n_cutbacks), "preload_s": round(float(state.wall_time_s), 1),
            "moments_Nm": [float(m) for m in state.moments_Nm],
            "n_contact_nodes": int(state.n_in_contact),
            # the covering's compression and the range of its linear Winkler law (10 % of its
            # thickness, fe_core.preload "The covering as the compliant contact surface")
            "covering_compression_m": float(state.max_penetration_m),
            "covering_compression_limit_m": float(state.penetration_tol_m)}


#: below this smallest det F (soft tissue, degree-4 points) the preload's strains are flagged
DISTORTION_J_MIN = 0.1


def distortion_summary(mesh, state) -> dict:
    """``soft_tissue_det_F_range`` of a preloaded state at degree-4 quadrature points
    (``fe_core.preload.element_jacobian_range``), logged as a warning when its minimum is below
    ``DISTORTION_J_MIN``: the element shapes, not the tissue, then set the strain peaks."""
    from fe_core.preload import element_jacobian_range
    jmin, jmax = element_jacobian_range(mesh, state.displacement_m)
    names = np.asarray(mesh.group_names)[np.asarray(mesh.element_group)]
    soft = np.char.startswith(names.astype(str), "soft_")
    lo, hi = float(jmin[soft].min()), float(jmax[soft].max())
    if lo < DISTORTION_J_MIN:
        log(f"warning: preload {state.grip_force_N:.3f} N: soft-tissue elements are "
            f"distorted inside (det F from {lo:.3g} to {hi:.3g} at degree-4 points, "
            f"{int(np.sum(jmin[soft] < DISTORTION_J_MIN))} elements below "
            f"{DISTORTION_J_MIN}); strain and pressure peaks are unreliable on this mesh")
    return {"soft_tissue_det_F_range": [round(lo, 4), round(hi, 4)]}


def skin_overclosure_summary(mesh, state) -> dict:
    """``skin_overclosure_m`` of a preloaded state (``fe_core.preload.skin_overclosure_m``):
    how far the skin's vertices and its P2 facet midpoints reach into the covered handle;
    logged as a warning when, with contact on the vertices only (``[contact] nodes =
    "vertices"``), a midpoint goes deeper than the covering's linear range. (With ``"p2"``
    every skin node is a contact node and both figures are the covering's compression.)"""
    from fe_core.preload import skin_overclosure_m
    over = skin_overclosure_m(mesh, state.displacement_m)
    if state.contact_nodes == "vertices" and over["midpoints"] > state.penetration_tol_m:
        log(f"warning: preload {state.grip_force_N:.3f} N: the skin between contact "
            f"nodes reaches {over['midpoints'] * 1e3:.2f} mm into the covered handle (contact "
            f"vertices {over['vertices'] * 1e3:.2f} mm, covering {mesh.covering_thickness_m * 1e3:g}"
            f" mm): contact acts on the skin's vertices only ([contact] nodes = \"p2\" puts it on "
            f"every skin node); pressure and strain near the contact are unreliable")
    return {"skin_overclosure_m": {k: round(v, 7) for k, v in over.items()}}
