"""Build ``FingerFE.fmu`` (FMI 2.0 co-simulation, pythonfmu) from a ROM stack, or with
``native=True`` ``FingerFE_native.fmu`` (the same model in plain C, compiled with gcc: no Python
needed at run time). The command ``python build_fmu.py`` at the repository root is a thin
wrapper around :func:`main` (kept there because the design card names it).

    python build_fmu.py [--rom FILE.npz] [--preset coarse|default|fine] [--out DIR] [--native] [--fmi3]
                        [--platforms linux64,win64] [--rig-freq HZ] [--rig-grip N] [--rig-dt S]
                        [--no-rig]

``--fmi3`` adds ``FingerFE_native_fmi3.fmu``, the native FMU as FMI 3.0 co-simulation.
``--platforms`` lists the platforms the native FMUs carry binaries for: this one always, win64
cross-compiled with MinGW-w64 (``x86_64-w64-mingw32-gcc``). Without it every cross target
whose compiler is on PATH is added; a missing cross compiler leaves that platform out with one
line on stderr and never fails the build.

With the native FMU, the root script also builds the rig (:func:`build_rig`): ``PalmArm.fmu``,
``Shaker.fmu`` and ``ShakerDrive.fmu`` (``fmu_src.statespace_fmu``; the blocks' matrices and the
coil voltages come from the root script, which may import ``lumped``: this package must not)
and ``FingerRig.ssp`` (``fmu_src.ssp``), a sine at ``--rig-freq`` (default 100 Hz) at the
configured handle velocity, the static grip ``--rig-grip`` and the step ``--rig-dt`` (``RIG_DT``).

Without ``--rom`` the root script computes the ROM stack of ``--preset`` with the application's
stages (from the shipped preload states; reused from the cache when present), because only it
may import ``fingervib``. ``python -m fmu_src.build`` without ``--rom`` uses the stack of
``fingervib run`` (``fmu_src.romdata.default_rom_path()``). There is deliberately no built-in
fallback model: an FMU called FingerFE must contain the FE finger, so if no ROM exists the build
stops and says how to make one.

The FMU's ``resources/`` holds the slave script ``fingervib_fingerfe_slave.py``, the package
``fingervib_fingerfe_rt`` (copies of ``fmu_src/stepper.py``, ``fmu_src/romdata.py``,
``fmu_src/variables.py`` and ``fmu_src/blas.py``; the unique names avoid collisions between pythonfmu FMUs sharing one
interpreter) and the ROM as ``fingerfe_rom.npz``. State get/set and serialisation are declared
supported. Its ``binaries/linux64/FingerFE.so`` is a guard library compiled here with gcc
(``fmu_src.pythonfmu_shim``): it validates every call (GUID, calling sequence, value references,
causality, ranges, FMU states), refuses user errors with fmi2Error and a logged message, and
forwards valid calls to pythonfmu's library shipped beside it.

The native FMU (``fmu_src.native_fmu``) has the same variables and behaviour; its
``binaries/`` hold this platform's library, its ``sources/`` the C source for other platforms.
It lives in the package (not in the root script) so that the installed package never imports a
repository-root module.
"""
from __future__ import annotations

import argparse
import signal
import shutil
import sys
import tempfile
from pathlib import Path

from dataclasses import dataclass
from typing import Callable

from .native_fmu import partial_file
from .pythonfmu_shim import ShimBuildError, install_shim
from .romdata import RomDataError, default_rom_path, load_rom_stack
from .variables import fmu_variables

SRC = Path(__file__).resolve().parent
SLAVE_MODULE = "fingervib_fingerfe_slave"
RT_PACKAGE = "fingervib_fingerfe_rt"
ROM_FILE = "fingerfe_rom.npz"  # must match fingervib_fingerfe_slave.ROM_FILE


class BuildError(RuntimeError):
    """The FMU cannot be built (no ROM, invalid ROM, builder failure)."""


def _load_stack(rom):
    """(path, RomStack) of ``rom`` or of the default ROM; BuildError with instructions if absent."""
    if rom is None:
        rom = default_rom_path()
        if not Path(rom).is_file():
            raise BuildError(
                f"no finger ROM found at {rom}: run `fingervib run` to compute it, "
                f"or pass --rom FILE.npz")
    rom = Path(rom)
    if not rom.is_file():
        raise BuildError(f"ROM file {rom} does not exist")
    try:
        stack = load_rom_stack(rom)  # fail here with the contract's message, not inside the builder
    except RomDataError as exc:
        raise BuildError(f"invalid ROM stack: {exc}") from exc
    return rom, stack


def build_native_fmu(rom: str | Path | None = None, out: str | Path = ".", fmi_version: int = 2,
                     platforms=None) -> Path:
    """Build ``FingerFE_native.fmu`` (plain C, gcc; with ``fmi_version=3``
    ``FingerFE_native_fmi3.fmu``, FMI 3.0) into ``out`` and return its path; ``platforms``:
    the cross targets to add (``platforms.select_targets``; None: those whose compiler is found)."""
    import zipfile

    from .native_fmu import NativeBuildError, build_native_fmu as _build

    rom, stack = _load_stack(rom)
    try:
        fmu = _build(stack, out, fmi_version=fmi_version, platforms=platforms)
    except NativeBuildError as exc:
        raise BuildError(str(exc)) from exc
    with zipfile.ZipFile(fmu) as z:
        plats = sorted({n.split("/")[1] for n in z.namelist() if n.startswith("binaries/") and n.count("/") == 2})
    print(f"built {fmu} from {rom} ({stack.n_levels} grip levels "
          f"{stack.grip_range_N[0]:g}-{stack.grip_range_N[1]:g} N, native C, FMI {fmi_version}.0, "
          f"binaries {', '.join(plats)})")
    return fmu


def build_fmu(rom: str | Path | None = None, out: str | Path = ".", native: bool = False,
              platforms=None) -> Path:
    """Build ``FingerFE.fmu`` (or with ``native`` ``FingerFE_native.fmu``, for ``platforms``)
    into ``out`` from the ROM stack ``rom`` and return its path."""
    if native:
        return build_native_fmu(rom, out, platforms=platforms)
    rom, stack = _load_stack(rom)
    from pythonfmu import FmuBuilder

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="fingerfe_stage_") as tmp:
        stage = Path(tmp)
        script = stage / f"{SLAVE_MODULE}.py"
        shutil.copy2(SRC / f"{SLAVE_MODULE}.py", script)
        pkg = stage / RT_PACKAGE
        pkg.mkdir()
        (pkg / "__init__.py").write_text(
            '"""Runtime copy of fmu_src (stepper, romdata, variables, blas) bundled into FingerFE.fmu."""\n')
        for mod in ("stepper.py", "romdata.py", "variables.py", "blas.py"):
            shutil.copy2(SRC / mod, pkg / mod)
        rom_copy = stage / ROM_FILE
        shutil.copy2(rom, rom_copy)
        # The builder imports the script (and instantiates the slave) in this process. Remove
        # what it imported afterwards, so an FMU loaded later in this process imports its own
        # bundled copy rather than these staging modules.
        before_path, before_mods = list(sys.path), set(sys.modules)
        # built and guarded in the staging directory, then moved into ``out`` in one rename:
        # an interrupted or failed build never leaves a half-written FingerFE.fmu behind
        try:
            staged = FmuBuilder.build_FMU(
                script, dest=stage, project_files=[pkg, rom_copy],
                canGetAndSetFMUstate=True, canSerializeFMUstate=True)
        except Exception as exc:  # the builder raises assorted types; report them uniformly
            raise BuildError(f"pythonfmu failed to build the FMU: {exc!r}") from exc
        finally:
            sys.path[:] = before_path
            for name in set(sys.modules) - before_mods:
                if name == SLAVE_MODULE or name.split(".")[0] == RT_PACKAGE:
                    del sys.modules[name]
        try:  # the guard in front of pythonfmu's library (fmu_src.pythonfmu_shim)
            install_shim(Path(staged), fmu_variables(stack))
        except ShimBuildError as exc:
            raise BuildError(str(exc)) from exc
        fmu = out / Path(staged).name
        with partial_file(fmu) as part:
            shutil.copyfile(staged, part)
    print(f"built {fmu} from {rom} ({stack.n_levels} grip levels "
          f"{stack.grip_range_N[0]:g}-{stack.grip_range_N[1]:g} N, "
          f"{len(stack.input_names)} inputs, {len(stack.output_names)} outputs)")
    return Path(fmu)


#: the rig SSP's communication step: libcosim exchanges once per step (Jacobi), which at the
#: co-simulation check's 50 us puts T 2-3 % off the FE direct solve at 25-150 Hz; at 12.5 us
#: within 0.8 % (tests/fingervib/test_system_model.py); libcosim ran the coarse FE finger's rig at
#: ~16 000 steps/s here (0.2x real time at 12.5 us, 2 cores shared with other jobs)
RIG_DT = 1.25e-5
RIG_FREQ_HZ = 100.0


@dataclass(frozen=True)
class RigBlocks:
    """What the rig needs from outside this package: the palm/arm's and the shaker's state
    space, each ``(A, B, C, D, input_names, output_names)``, and ``drive_volts(freq_hz)`` ->
    the three coil-voltage phasors (V) of the excitation."""
    palm: tuple
    shaker: tuple
    drive_volts: Callable


def build_rig(finger_fmu: str | Path, out: str | Path, rig: RigBlocks, freq_hz: float = RIG_FREQ_HZ,
              grip_N: float | None = None, dt: float = RIG_DT, platforms=None) -> Path:
    """``PalmArm.fmu``, ``Shaker.fmu``, ``ShakerDrive.fmu`` and ``FingerRig.ssp`` (finger +
    palm/arm + shaker + excitation at ``freq_hz``, step ``dt``, static grip ``grip_N``, default
    that of the finger FMU's default) into ``out``; returns the SSP's path."""
    from fmpy import read_model_description

    from .native_fmu import NativeBuildError
    from .ssp import write_rig_ssp
    from .statespace_fmu import build_palm_arm_fmu, build_shaker_drive_fmu, build_shaker_fmu
    if not 0 < freq_hz < 0.5 / dt:
        raise BuildError(f"rig frequency {freq_hz:g} Hz outside (0, {0.5 / dt:g}) Hz (Nyquist of the "
                         f"{dt:g} s step)")
    if grip_N is None:
        md = read_model_description(str(finger_fmu))
        grip_N = next(float(v.start) for v in md.modelVariables if v.name == "grip_force_N_static")
    try:
        palm = build_palm_arm_fmu(out, rig.palm[:4], rig.palm[4], rig.palm[5], platforms)
        shaker = build_shaker_fmu(out, rig.shaker[:4], rig.shaker[4], rig.shaker[5], platforms)
        drive = build_shaker_drive_fmu(out, freq_hz, rig.drive_volts(freq_hz), dt, platforms)
    except NativeBuildError as exc:
        raise BuildError(str(exc)) from exc
    ssp = write_rig_ssp(out, finger_fmu, palm, shaker, drive, grip_N, dt)
    print(f"built {palm.name}, {shaker.name}, {drive.name} and {ssp} (finger + palm/arm + shaker, "
          f"coil voltages at {freq_hz:g} Hz, {grip_N:g} N, step {dt:g} s)")
    return ssp


def main(argv: list[str] | None = None, prog: str | None = None, compute_rom=None,
         presets: tuple[str, ...] = (), default_preset: str | None = None, rig_blocks=None) -> int:
    """The ``build_fmu.py`` command: parse ``argv``, build, return the exit status.

    Without ``--native`` both FMUs are built (the native one when a C compiler is found), with
    ``--native`` the native one only. ``compute_rom(preset) -> Path``, when given (the root
    script passes the application's ROM stages; this package must not import them), provides
    the ROM stack when ``--rom`` is absent, for ``--preset`` (one of ``presets``) and the
    ``--config`` overlay; without it the stack of ``fingervib run`` is used.
    ``rig_blocks(config_path, rom_path) -> RigBlocks``, when given (the root script), has the
    rig built beside the native FMU (:func:`build_rig`)."""
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    rom_help = ("ROM stack .npz (default: computed for --preset, or reused from the cache)"
                if compute_rom else f"ROM stack .npz (default: {default_rom_path()})")
    parser.add_argument("--rom", type=Path, default=None, help=rom_help)
    if compute_rom:
        parser.add_argument("--preset", choices=presets, default=default_preset,
                            help=f"mesh preset of the computed ROMs (default {default_preset})")
        parser.add_argument("--config", type=Path, default=None,
                            help="TOML laid over the embedded default configuration for the "
                                 "computed ROMs (e.g. other grip levels), as fingervib --config")
    parser.add_argument("--out", type=Path, default=Path("."), help="output directory (default .)")
    parser.add_argument("--native", action="store_true",
                        help="build only FingerFE_native.fmu (plain C, needs gcc); without it both FMUs "
                             "are built (the native one when gcc is installed)")
    parser.add_argument("--fmi3", action="store_true",
                        help="also build FingerFE_native_fmi3.fmu: the native FMU as FMI 3.0 "
                             "co-simulation (same C core; needs gcc)")
    from .platforms import platform_names
    parser.add_argument("--platforms", type=_platform_list, default=None, metavar="LIST",
                        help=f"comma-separated platforms of the native FMUs' binaries, of "
                             f"{','.join(platform_names())} (this platform's is always built; "
                             f"default: every cross target whose compiler is on PATH; a missing "
                             f"cross compiler leaves its platform out with a message)")
    if rig_blocks:
        parser.add_argument("--rig-freq", type=float, default=RIG_FREQ_HZ, metavar="HZ",
                            help=f"excitation frequency of FingerRig.ssp (default {RIG_FREQ_HZ:g})")
        parser.add_argument("--rig-dt", type=float, default=RIG_DT, metavar="S",
                            help=f"communication step of FingerRig.ssp (default {RIG_DT:g} s)")
        parser.add_argument("--rig-grip", type=float, default=None, metavar="N",
                            help="static grip of FingerRig.ssp (default: the finger FMU's default)")
        parser.add_argument("--no-rig", action="store_true",
                            help="do not build the rig FMUs and FingerRig.ssp")
    args = parser.parse_args(argv)
    # SIGTERM as Ctrl-C: the same clean exit with one line (143 = 128 + 15)
    prev = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        rom = args.rom
        if rom is None and compute_rom is not None:
            rom = compute_rom(args.preset, args.config)
        native = None
        if args.native:
            native = build_native_fmu(rom, args.out, platforms=args.platforms)
        else:
            build_fmu(rom, args.out)
            from .platforms import c_compiler
            if c_compiler() is not None:
                native = build_native_fmu(rom, args.out, platforms=args.platforms)
            else:
                print("build_fmu: no C compiler (gcc): FingerFE_native.fmu, the rig FMUs and "
                      "FingerRig.ssp not built", file=sys.stderr)
        if native is not None and rig_blocks and not args.no_rig:
            build_rig(native, args.out, rig_blocks(getattr(args, "config", None), _load_stack(rom)[0]),
                      args.rig_freq, args.rig_grip, args.rig_dt, platforms=args.platforms)
        if args.fmi3:  # after the FMI 2 FMUs: the same ROM, a separate file
            build_native_fmu(rom, args.out, fmi_version=3, platforms=args.platforms)
    except BuildError as exc:
        print(f"build_fmu: error: {exc}", file=sys.stderr)
        return 2
    except _Terminated:
        print("build_fmu: terminated (SIGTERM); nothing half-written was left", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("build_fmu: interrupted; nothing half-written was left", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, prev)
    return 0


def _platform_list(text: str) -> list[str]:
    """``--platforms``: comma-separated known platform names (an unknown one: a usage error
    before anything is built)."""
    from .platforms import platform_names
    names = [p.strip() for p in text.split(",") if p.strip()]
    unknown = [n for n in names if n not in platform_names()]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"unknown platform(s) {', '.join(unknown) or '(none)'}: "
                                         f"choose from {', '.join(platform_names())}")
    return names


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C."""


def _raise_terminated(signum, frame):
    raise _Terminated()


if __name__ == "__main__":
    sys.exit(main(prog="python -m fmu_src.build"))
