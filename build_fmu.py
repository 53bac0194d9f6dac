"""Build the finger FMUs: ``python build_fmu.py [--rom FILE.npz] [--preset P] [--out DIR] [--native] [--fmi3] [--platforms linux64,win64]``.

The command the design card names; it works on a fresh clone. Without ``--rom`` it computes the
finger's ROM stack for ``--preset`` with the application's stages (mesh → the shipped preload
states → ROMs at the configured grip levels, ``fingervib.stages.rom.rom_stack_stage``), or reuses
it from the cache (``$FINGERVIB_CACHE``), and then builds ``FingerFE.fmu`` and, where gcc is
installed, ``FingerFE_native.fmu``. The default preset is ``default``, the preset of
``fingervib run`` and of the README's results: the FMU contains the same ROMs as a run (a run's
cache is reused); ``--preset coarse`` builds a quicker, coarser finger. The native FMUs carry a
win64 DLL too when MinGW-w64 (``x86_64-w64-mingw32-gcc``) is on PATH (``--platforms``). With the
native FMU it builds the rig too (``--no-rig`` skips it): ``PalmArm.fmu``, ``Shaker.fmu``,
``ShakerDrive.fmu`` and ``FingerRig.ssp`` (finger + palm/arm + shaker + excitation, the
configuration's palm/arm and shaker, the coil voltages that move the palm-loaded handle at the
configured velocity, ``--rig-freq``), which libcosim runs on its own.

The builder itself is ``fmu_src.build`` (inside the package, so that installing fingervib never
installs or imports this root script); only this script imports ``fingervib``.
"""
import signal
import sys
from pathlib import Path


class _Terminated(KeyboardInterrupt):
    """SIGTERM while the builder's modules load (numpy, scipy: a second or more)."""


def _on_sigterm(signum, frame):
    raise _Terminated()


# a signal during the imports gets the same one-line exit as one during the build
signal.signal(signal.SIGTERM, _on_sigterm)
try:
    from fmu_src.build import BuildError, main
except KeyboardInterrupt as _exc:
    print("build_fmu: " + ("terminated (SIGTERM)" if isinstance(_exc, _Terminated)
                           else "interrupted") + " while starting; nothing was written",
          file=sys.stderr)
    sys.exit(143 if isinstance(_exc, _Terminated) else 130)

PRESETS = ("coarse", "default", "fine")
DEFAULT_PRESET = "default"


def compute_rom(preset: str, config_path: Path | None = None) -> Path:
    """The ROM stack file of ``preset`` at the grip levels of the configuration (the embedded
    default with ``config_path`` laid over it), computed or reused from the cache."""
    from fingervib.cache import StageCache, default_cache_dir
    from fingervib.config import load_config
    from fingervib.stages.mesh import mesh_stage
    from fingervib.stages.rom import rom_stack_stage

    config = load_config(config_path)
    cache_dir = default_cache_dir()
    print(f"build_fmu: computing (or reusing) the {preset} ROM stack at "
          f"{', '.join(f'{g:g}' for g in config.grip.levels_N)} N in {cache_dir}", file=sys.stderr)
    try:
        mesh = mesh_stage(config, preset, cache_dir)
        _, stack = rom_stack_stage(config, preset, list(config.grip.levels_N), StageCache(cache_dir), mesh)
    except Exception as exc:  # the stages raise assorted types; report them as a build error
        raise BuildError(f"cannot compute the {preset} ROM stack: {exc}; pass --rom FILE.npz "
                         f"to use an existing one") from exc
    return stack


def rig_blocks(config_path: Path | None, rom_path: Path):
    """``fmu_src.build.RigBlocks`` of the configuration (embedded default + ``config_path``):
    its palm/arm (handle links along the FE model's axis → MCP direction, from the ROM stack)
    and triaxial shaker, and the coil voltages that move the palm-loaded handle with the
    configured velocity (amplitude, phase, direction) at a frequency."""
    import cmath
    import math

    import numpy as np

    from fingervib.config import load_config
    from fmu_src.build import RigBlocks
    from fmu_src.romdata import load_rom_stack
    from lumped.interconnect import palm_arm_on_shaker
    from lumped.palm_arm import (PALM_INPUTS, PALM_OUTPUTS, link_direction_from_point,
                                 palm_arm_matrices)
    from lumped.shaker import drive_phasors, triaxial_shaker_block

    config = load_config(config_path)
    levels = load_rom_stack(rom_path).provenance.get("levels", {})
    points = [lv.get("palm_point_m") for lv in levels.values() if lv.get("palm_point_m")]
    link = link_direction_from_point(points[0]) if points else (0.0, 1.0, 0.0)
    shaker = triaxial_shaker_block(config.shaker)
    rig = palm_arm_on_shaker(config.palm_arm, config.shaker, link)
    ex = config.excitation
    target = (ex.velocity_amplitude_m_per_s * cmath.exp(1j * math.radians(ex.phase_deg))
              * np.asarray(ex.direction, dtype=float))

    def drive_volts(freq_hz: float):
        return drive_phasors(rig, 2 * math.pi * freq_hz, target,
                             [f"shaker_voltage_{a}" for a in "xyz"], [f"handle_vel_{a}" for a in "xyz"])

    return RigBlocks((*palm_arm_matrices(config.palm_arm, link), PALM_INPUTS, PALM_OUTPUTS),
                     (shaker.A, shaker.B, shaker.C, shaker.D, list(shaker.input_labels),
                      list(shaker.output_labels)), drive_volts)


if __name__ == "__main__":
    sys.exit(main(prog="build_fmu.py", compute_rom=compute_rom, presets=PRESETS,
                  default_preset=DEFAULT_PRESET, rig_blocks=rig_blocks))
