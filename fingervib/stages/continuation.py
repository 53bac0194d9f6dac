"""Stage helper: a missing preload state continued from the nearest stored one (``[grip]
continuation``), for calibration and design studies that change a few parameters at a time.

Candidates are the cached states (their ``*.source.json`` records the preload inputs they were
computed with, ``stages.preload_inputs.record_inputs``) and the shipped states of the embedded default
configuration, at the same grip target, preset, mesh and preload code, whose non-numeric
inputs (soft-tissue pressure order, contact node set, ...) equal the request's. The nearest is
the one with the smallest summed relative change of the numeric inputs. Its parameters are
moved to the requested ones along a straight homotopy (:func:`interpolate`) by
``fe_core.preload.continue_preload``, which then root-searches the grip. A continuation that
fails is reported and the caller ramps as usual.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from fingervib.config import Config, _build
from fingervib.labels import grip_label
from fingervib.progress import log

#: the Config sections a preload depends on (``stages.preload_inputs.preload_inputs``)
SECTIONS = ("materials", "joints", "palm_arm", "contact")


class NotContinuable(ValueError):
    """Two inputs differ in something a homotopy cannot interpolate (a string, a length)."""


def _lerp(a, b, lam: float, where: str):
    if isinstance(a, bool) or isinstance(b, bool) or a is None or b is None \
            or isinstance(a, str) or isinstance(b, str):
        if a != b:
            raise NotContinuable(f"{where}: {a!r} → {b!r}")
        return a
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        if math.isinf(a) or math.isinf(b):
            if a != b:
                raise NotContinuable(f"{where}: {a!r} → {b!r}")
            return a
        return a + lam * (b - a) if a != b else a
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            raise NotContinuable(f"{where}: keys differ")
        return {k: _lerp(a[k], b[k], lam, f"{where}.{k}") for k in a}
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            raise NotContinuable(f"{where}: length {len(a)} → {len(b)}")
        return type(a)(_lerp(x, y, lam, f"{where}[{i}]") for i, (x, y) in enumerate(zip(a, b)))
    if a != b:
        raise NotContinuable(f"{where}: {a!r} → {b!r}")
    return a


def distance(inputs_a: dict, inputs_b: dict) -> float:
    """Summed relative change |ln(b/a)| of the numeric inputs (|b − a| where one is 0); raises
    NotContinuable if the two differ in anything not numeric."""
    _lerp(inputs_a, inputs_b, 0.0, "preload")          # the non-numeric parts equal
    total = 0.0

    def walk(a, b):
        nonlocal total
        if isinstance(a, dict):
            for k in a:
                walk(a[k], b[k])
        elif isinstance(a, (list, tuple)):
            for x, y in zip(a, b):
                walk(x, y)
        elif isinstance(a, (int, float)) and not isinstance(a, bool) and a != b:
            total += abs(math.log(b / a)) if a * b > 0 else abs(b - a)
    walk(inputs_a, inputs_b)
    return total


def interpolate(config: Config, inputs_from: dict, lam: float) -> Config:
    """``config`` with its preload inputs at λ along the straight path from ``inputs_from``
    (λ = 0) to its own (λ = 1)."""
    from fingervib.stages.preload_inputs import preload_inputs
    to = preload_inputs(config)
    mixed = _lerp(inputs_from, to, lam, "preload")
    sections = {s: _build(type(getattr(config, s)), mixed[s], s) for s in SECTIONS}
    grip = dataclasses.replace(config.grip,
                               moment_ratio_dip_pip_mcp=tuple(mixed["moment_ratio"]))
    return dataclasses.replace(config, grip=grip, **sections)


def candidates(config: Config, mesh, preset: str, grip_N: float, cache) -> list:
    """``[(distance, path, inputs)]`` of the stored states this request can continue from,
    nearest first (module docstring)."""
    from fingervib.config import config_from_dict
    from fingervib.stages.preload_inputs import preload_inputs, preload_path
    from fingervib.stages.shipped import read_preload_source, shipped_preload_path
    want = preload_inputs(config)
    found = {}
    label = grip_label(grip_N)
    for p in sorted((Path(cache.root) / "preload").glob(f"preload_{label}N_*.npz")):
        if p.name.endswith(".refused.npz"):
            continue
        src = read_preload_source(p)
        if (src.get("inputs") is None or src.get("preset") != preset
                or src.get("mesh_hash") != mesh.content_hash()):
            continue
        found[p.name] = (p, src["inputs"])
    if config.grip.shipped_states:     # the embedded default's shipped state of this level
        default = config_from_dict({})
        p = shipped_preload_path(preset, preload_path(default, mesh, preset, grip_N, cache))
        if p.exists() and p.name not in found:
            found[p.name] = (p, preload_inputs(default))
    out = []
    for name, (p, inputs) in found.items():
        try:
            d = distance(inputs, want)
        except NotContinuable:
            continue
        if d > 0:
            out.append((d, p, inputs))
    return sorted(out, key=lambda t: t[0])


def continued_state(config: Config, mesh, preset: str, grip_N: float, cache):
    """The state at ``grip_N`` continued from the nearest candidate, or None (no candidate, or
    the continuation failed: said in one line). The caller stores it."""
    from fe_core.preload import GripPreloadError, PreloadState, continue_preload, equilibrium_check
    from fingervib.stages.preload_inputs import equilibrium_accepted, preload_setup
    from fingervib.stages.shipped import read_preload_source
    found = candidates(config, mesh, preset, grip_N, cache)
    if not found:
        return None
    d, path, inputs = found[0]
    try:
        start = PreloadState.load(path)
        base = preload_setup(interpolate(config, inputs, 0.0), mesh)
        chk = equilibrium_check(base, start)
    except Exception as exc:
        log(f"preload {grip_label(grip_N)} N: cannot continue from {path.name} ({exc})")
        return None
    if not equilibrium_accepted(chk, read_preload_source(path), grip_N)[0]:
        log(f"preload {grip_label(grip_N)} N: {path.name} is not an equilibrium of the "
            f"installed code (residual {chk['residual_N']:.3g} N); not continuing from it")
        return None
    log(f"preload {grip_label(grip_N)} N ({preset}): continuing from {path.name} "
        f"(summed relative change of the inputs {d:.3g}) ...")
    try:
        state = continue_preload(
            lambda lam: base if lam == 0.0 else preload_setup(
                interpolate(config, inputs, lam), mesh), start, grip_N)
    except GripPreloadError as exc:
        log(f"preload {grip_label(grip_N)} N: continuation failed ({exc}); ramping instead")
        return None
    return state, {"source": "continued", "from": path.name, "input_distance": d}
