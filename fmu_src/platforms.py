"""The platforms the native FMUs carry binaries for, their compilers, and compiling for them
(used by ``native_fmu`` and ``statespace_fmu``): this platform with gcc, win64 with MinGW-w64,
darwin and linux aarch64 with zig's clang (``TARGETS``; ``native_fmu``'s docstring; README,
Platforms). Apart from ``native_fmu`` so that each module stays a readable size; ``native_fmu``
re-exports these names."""
from __future__ import annotations

import shutil
import struct
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

CFLAGS = ("-O3", "-std=c99", "-fPIC", "-shared", "-Wall", "-Wextra", "-Wno-unused-parameter")


class NativeBuildError(RuntimeError):
    """The native FMU cannot be built (no compiler, a level not block-diagonalisable, ...)."""


def platform_folder(fmi_version: int = 2) -> str:
    """``binaries/`` folder of this platform: FMI 2 names (linux64), FMI 3 tuples (x86_64-linux)."""
    from fmpy import platform, platform_tuple
    return platform_tuple if fmi_version == 3 else platform


def c_compiler() -> str | None:
    """Path of the C compiler the native builds use (gcc, else cc), or None."""
    return shutil.which("gcc") or shutil.which("cc")


@dataclass(frozen=True)
class Target:
    """A platform the native FMUs can carry a binary for."""
    name: str                     # the platform's name here; FMI 2 platform folder (binaries/<name>/)
    fmi3: str                     # FMI 3 platform tuple (binaries/<fmi3>/)
    suffix: str                   # shared-library file suffix
    compilers: tuple[str, ...]    # the compiler, first found on PATH (none: zig, from PyPI)
    install: str                  # how to get it (the message when it is missing)
    flags: tuple[str, ...] = ()   # added to CFLAGS
    zig: tuple[str, ...] = ()     # zig cc target triples (two: an FMI 2 universal Mach-O)
    fmi2: bool = True             # FMI 2.0 defines a platform folder for it
    auto: bool = True             # built when no --platforms are given and its compiler is found


ZIG_INSTALL = "pip install ziglang"
#: Cross targets (the host's own binary is always built, with ``c_compiler``). win64: MinGW-w64
#: GCC (module docstring); -static-libgcc so that the DLL needs no libgcc_s_seh-1.dll, -s
#: (stripped) because MinGW leaves its static runtime's symbols in (240 KB instead of 60 KB).
#: darwin and linux aarch64: zig's clang (``ziglang`` on PyPI, ``python -m ziglang cc``), with
#: its own macOS and glibc stubs, asked for by name only (``auto=False``: a zig build of a
#: target takes ~3 s with zig's cache warm and ~40 s cold, which every FMU built by the test
#: suite would pay). FMI 2.0 defines ``darwin64`` but no aarch64 folder: its ``darwin64`` library
#: is a universal Mach-O (x86_64 + arm64, joined by :func:`fat_macho`), and linux aarch64 is
#: carried by the FMI 3 FMU only (``aarch64-linux``); FMI 3 has ``x86_64-darwin`` and
#: ``aarch64-darwin`` apart.
TARGETS = {
    "win64": Target("win64", "x86_64-windows", ".dll", ("x86_64-w64-mingw32-gcc",),
                    "apt-get install gcc-mingw-w64-x86-64", ("-static-libgcc", "-s")),
    "darwin64": Target("darwin64", "x86_64-darwin", ".dylib", (), ZIG_INSTALL, ("-s",),
                       zig=("x86_64-macos", "aarch64-macos"), auto=False),
    "aarch64-darwin": Target("aarch64-darwin", "aarch64-darwin", ".dylib", (), ZIG_INSTALL, ("-s",),
                             zig=("aarch64-macos",), fmi2=False, auto=False),
    "aarch64-linux": Target("aarch64-linux", "aarch64-linux", ".so", (), ZIG_INSTALL, ("-s",),
                            zig=("aarch64-linux-gnu",), fmi2=False, auto=False),
}


def zig_cc() -> tuple[str, ...] | None:
    """The command of zig's C compiler from the ``ziglang`` package, or None."""
    import importlib.util
    return (sys.executable, "-m", "ziglang", "cc") if importlib.util.find_spec("ziglang") else None


#: Mach-O CPU types (mach/machine.h) of the slices :func:`fat_macho` joins
_MACHO_CPU = {0x01000007: "x86_64", 0x0100000C: "arm64"}


def fat_macho(slices: list[bytes]) -> bytes:
    """A universal (fat) Mach-O file of 64-bit Mach-O ``slices``, as ``lipo -create`` writes one:
    a big-endian header (magic 0xCAFEBABE, count), one (cputype, cpusubtype, offset, size,
    align) record per slice, each slice at a 2^14-byte boundary (the arm64 page size)."""
    align = 14
    recs, body, offset = [], b"", 4096
    for sl in slices:
        magic, cpu, sub = struct.unpack_from("<III", sl, 0)
        if magic != 0xFEEDFACF or cpu not in _MACHO_CPU:
            raise NativeBuildError(f"not a 64-bit x86_64/arm64 Mach-O slice (magic {magic:#x}, cpu {cpu:#x})")
        offset = -(-offset // (1 << align)) * (1 << align)
        recs.append(struct.pack(">5I", cpu, sub, offset, len(sl), align))
        body += b"\0" * (offset - 4096 - len(body)) + sl
        offset += len(sl)
    head = struct.pack(">2I", 0xCAFEBABE, len(slices)) + b"".join(recs)
    return head + b"\0" * (4096 - len(head)) + body


def host_target() -> Target:
    """This platform as a :class:`Target` (compiler: ``c_compiler``)."""
    plat = platform_folder()
    ext = {"linux": ".so", "darwin": ".dylib", "win": ".dll"}
    suffix = next((e for k, e in ext.items() if plat.startswith(k)), ".so")
    return Target(plat, platform_folder(3), suffix, ("gcc", "cc"), "install gcc")


def target_compiler(target: Target):
    """``target``'s C compiler: a path, or for zig targets the command (a tuple); None if absent."""
    if target.name == platform_folder():
        return c_compiler()
    if target.zig:
        return zig_cc()
    return next((p for p in map(shutil.which, target.compilers) if p), None)


def platform_names() -> list[str]:
    """Every platform name ``platforms`` accepts: this one and the cross targets."""
    return [platform_folder()] + [n for n in TARGETS if n != platform_folder()]


_SAID: set[str] = set()


def _say_once(msg: str) -> None:
    """``msg`` on stderr unless this process said it already (a run builds several FMUs)."""
    if msg not in _SAID:
        _SAID.add(msg)
        print(msg, file=sys.stderr)


def select_targets(platforms=None, say=None) -> list[tuple[Target, str]]:
    """(target, compiler) of each platform to build: this platform's first (always: a missing
    host compiler is the caller's NativeBuildError), then the requested cross targets
    (``platforms``: names or a comma-separated string; None: every cross target whose compiler
    is found). A cross target whose compiler is missing is left out with one line through
    ``say`` (default: stderr, once per process and platform) naming the compiler; an unknown
    name is a NativeBuildError."""
    say = say or _say_once
    host = host_target()
    if isinstance(platforms, str):
        platforms = [p for p in platforms.split(",") if p.strip()]
    names = ([p.strip() for p in platforms] if platforms is not None
             else [n for n, t in TARGETS.items() if t.auto])
    unknown = [n for n in names if n != host.name and n not in TARGETS]
    if unknown:
        raise NativeBuildError(f"unknown platform(s) {', '.join(unknown)}: choose from "
                               f"{', '.join(platform_names())}")
    chosen = [(host, target_compiler(host))]
    for n in dict.fromkeys(names):
        if n == host.name:
            continue
        cc = target_compiler(TARGETS[n])
        if cc is None:
            what = "zig (the ziglang package)" if TARGETS[n].zig else f"{TARGETS[n].compilers[0]} on PATH"
            say(f"native FMU: no {n} binary: cross compiler {what} not found "
                f"({TARGETS[n].install}); built without it")
        else:
            chosen.append((TARGETS[n], cc))
    return chosen


def compile_c(src: Path, lib: Path, cc, includes, extra=(), target: Target | None = None,
              triples=None) -> Path:
    """``cc CFLAGS [target flags] [-target triple] [extra] -I... src -o lib -lm``; a failure or
    any warning is a NativeBuildError (warnings are bugs in these sources, on every platform).
    ``cc``: a path or a command (zig's); ``triples``: the zig target triples (default the
    target's), two of them compiled apart and joined into a universal Mach-O."""
    triples = list(target.zig if (triples is None and target is not None) else (triples or ()))
    if len(triples) > 1:
        slices = []
        for t in triples:
            part = lib.with_name(f"{lib.stem}.{t}{lib.suffix}")
            slices.append(compile_c(src, part, cc, includes, extra, target, [t]).read_bytes())
            part.unlink()
        lib.write_bytes(fat_macho(slices))
        return lib
    flags = target.flags if target else ()
    cmd = [*([cc] if isinstance(cc, (str, Path)) else cc), *CFLAGS, *flags,
           *(["-target", triples[0]] if triples else []), *extra]
    for d in includes:
        cmd += ["-I", str(d)]
    cmd += [str(src), "-o", str(lib), "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    where = f" for {target.name}" if target else ""
    if r.returncode != 0:
        raise NativeBuildError(f"compiling {src.name}{where} failed:\n{' '.join(cmd)}\n{r.stderr}")
    if r.stderr.strip():
        raise NativeBuildError(f"compiler warnings in {src.name}{where}:\n{r.stderr}")
    return lib
