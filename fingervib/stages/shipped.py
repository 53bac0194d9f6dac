"""Stage: serving the preload states shipped with the package.

The coarse and default presets' states of the embedded default configuration ship in
``fingervib/preload_states/<preset>/``, named exactly as the cache names them
(``fingervib.stages.preload_inputs.preload_path``: the grip and the hash of everything the state
depends on), so a file is only ever found for the inputs it was computed from. A shipped file
is copied into the cache only after its equilibrium is re-evaluated with the installed code;
the record of that check is kept beside the cache entry (``*.source.json``) and reported as
``preload_source`` in summary.json.
"""
from __future__ import annotations

import json
from pathlib import Path

from fingervib.cache import atomic_write_bytes, atomic_write_text
from fingervib.labels import grip_label
from fingervib.progress import log

#: preload states shipped with the package (``fingervib/preload_states/<preset>/``), named as
#: the cache names them (the grip and the hash of everything the state depends on, preset and
#: mesh included)
SHIPPED_PRELOAD_DIR = Path(__file__).resolve().parent.parent / "preload_states"


def source_path(preload_path: Path) -> Path:
    """Where the record of a cached state's origin lives (beside the cache entry)."""
    return preload_path.with_name(preload_path.stem + ".source.json")


def shipped_preload_path(preset: str, preload_path: Path) -> Path:
    return SHIPPED_PRELOAD_DIR / preset / preload_path.name


def ship_preload_file(src: Path, preset: str, preload_path: Path) -> Path:
    """Copy a verified state file ``src`` into the package (``shipped_preload_path``, atomic),
    removing that grip level's files of other keys (another config, mesh or code: stale)."""
    dst = shipped_preload_path(preset, preload_path)
    level = dst.name.rsplit("_", 1)[0]            # preload_<G>N
    for old in dst.parent.glob(f"{level}_*.npz"):
        if old.name != dst.name:
            log(f"ship: {dst.name} replaces {old.name}")
            old.unlink()
    atomic_write_bytes(dst, Path(src).read_bytes())
    return dst


def serve_shipped_preload(preset: str, path: Path, grip_N: float, setup):
    """Copy the shipped state of this cache entry (``shipped_preload_path``: same file name, so
    the same config, preset, grip, mesh and preload code; the caller checks that it exists and
    that ``grip.shipped_states`` is on) into the cache if it is an equilibrium of the current
    code: residual within Newton's acceptance and grip within the root search's tolerance
    (``fe_core.preload.equilibrium_check``). Returns the state, or None (failing the check:
    then it is said and the ramp runs)."""
    src = shipped_preload_path(preset, path)
    from fe_core.preload import PreloadState, equilibrium_check
    from fingervib.stages.preload_inputs import equilibrium_accepted
    try:
        state = PreloadState.load(src)
        chk = equilibrium_check(setup, state)
    except Exception as exc:     # unreadable, or another mesh / contact model: not usable
        log(f"preload {grip_label(grip_N)} N: shipped state {src.name} not usable ({exc}); "
            "computing it")
        return None
    ok, _, rtol = equilibrium_accepted(chk, {}, grip_N)   # no residual of its own recorded
    if not ok:
        log(f"preload {grip_label(grip_N)} N: shipped state {src.name} is not an equilibrium of "
            f"the current code (residual {chk['residual_N']:.3g} N, acceptance "
            f"{chk['tolerance_N']:.3g} N; grip {chk['grip_force_N']:.4f} N, target within "
            f"{rtol:.1%}); computing it")
        return None
    atomic_write_bytes(path, src.read_bytes())   # never a half-written cache entry
    import datetime
    from fe_core.preload import PRELOAD_CODE_VERSION
    now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    source = {"source": "shipped", "file": src.name, "residual_N": chk["residual_N"],
              "tolerance_N": chk["tolerance_N"], "grip_force_N": chk["grip_force_N"],
              "ramp_wall_time_s": float(state.wall_time_s),
              "check": {"at": now, "residual_N": chk["residual_N"],
                        "accepted_N": chk["tolerance_N"], "grip_force_N": chk["grip_force_N"],
                        "code": PRELOAD_CODE_VERSION}}
    atomic_write_text(source_path(path), json.dumps(source, indent=1))
    log(f"preload {grip_label(grip_N)} N: the shipped state, an equilibrium of the current code "
        f"(residual {chk['residual_N']:.2g} N ≤ {chk['tolerance_N']:.2g} N, grip "
        f"{chk['grip_force_N']:.3f} N); its ramp took {state.wall_time_s:.0f} s where it was made")
    return state


def read_preload_source(preload_path: Path) -> dict:
    """Where the cached state at ``preload_path`` came from: ``{"source": "computed"}`` or the
    shipped file and its equilibrium check (:func:`serve_shipped_preload`)."""
    p = source_path(preload_path)
    if p.exists():
        try:
            return json.loads(p.read_text())
        except (OSError, ValueError):
            pass
    return {"source": "computed"}
