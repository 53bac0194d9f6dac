"""The native FMUs' darwin and linux aarch64 binaries (``fmu_src.platforms.TARGETS``: zig's clang
from the ``ziglang`` package, asked for by name): the right file format and architecture, the
FMI functions exported, fmpy validate clean; where Debian's qemu-user and the aarch64 C library
(libc6-arm64-cross) are installed, a C host compiled for aarch64 steps the aarch64-linux library
under qemu to within 1e-12 of scale of the x86_64-linux one. No macOS machine ran the dylibs.

Skips (with the reason) where zig, gcc or qemu are missing: ``.ci/run`` installs them (README,
Platforms).
"""
import importlib.util
import os
import shutil
import struct
import subprocess
import zipfile

import numpy as np
import pytest

from fmu_src import native_fmu, platforms, romdata, statespace_fmu
from tests.fmu_src.synthetic_rom import write_modal_integrated_stack
from tests.fmu_src.test_native_win64 import PORTABLE_HOST3, fmi2_cosimulation_functions, parse, so_exports

pytestmark = [
    pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is not installed"),
    pytest.mark.skipif(importlib.util.find_spec("ziglang") is None,
                       reason="zig is not installed (pip install ziglang, the 'cross' extra)"),
]
ZIG = ["darwin64", "aarch64-darwin", "aarch64-linux"]
QEMU_ROOT = "/usr/aarch64-linux-gnu"   # Debian's libc6-arm64-cross: the aarch64 loader and libc


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    """(FMI 2 FMU, FMI 3 FMU, state-space FMU), each asked for every zig platform."""
    out = tmp_path_factory.mktemp("zig")
    stack = romdata.load_rom_stack(write_modal_integrated_stack(out / "modal_stack.npz"))
    sig = statespace_fmu.Signal
    ss = statespace_fmu.build_statespace_fmu(
        out, "TwoState", [[-1.0, 2.0], [-2.0, -1.0]], [[1.0], [0.0]], [[1.0, 0.0]], [[0.5]],
        [sig("u", "N", "input")], [sig("y", "m", "output")], "test block", platforms=ZIG)
    return (native_fmu.build_native_fmu(stack, out, platforms=ZIG),
            native_fmu.build_native_fmu(stack, out, fmi_version=3, platforms=ZIG), ss)


def binaries(fmu) -> dict:
    """{platform folder: library bytes} of an FMU."""
    with zipfile.ZipFile(fmu) as z:
        return {n.split("/")[1]: z.read(n) for n in z.namelist()
                if n.startswith("binaries/") and n.count("/") == 2}


# ----------------------------------------------------------------------------------------------
# File formats, read here (no lipo/otool on linux): ELF e_machine; Mach-O 64 header and symbol
# table (LC_SYMTAB, nlist_64); the universal header (big-endian fat_arch records)
ELF_AARCH64, ELF_X86_64 = 183, 62
MACHO_X86_64, MACHO_ARM64, MH_DYLIB, LC_SYMTAB = 0x01000007, 0x0100000C, 6, 0x2


def elf_machine(blob: bytes) -> int:
    assert blob[:4] == b"\x7fELF" and blob[4] == 2 and blob[5] == 1  # ELF64, little endian
    return struct.unpack_from("<H", blob, 18)[0]


def macho_slices(blob: bytes) -> list[bytes]:
    """The Mach-O 64 images in ``blob``: itself, or the slices of a universal file."""
    if struct.unpack_from(">I", blob)[0] == 0xCAFEBABE:
        n = struct.unpack_from(">I", blob, 4)[0]
        recs = [struct.unpack_from(">5I", blob, 8 + 20 * i) for i in range(n)]
        for cpu, _, off, size, align in recs:
            assert off % (1 << align) == 0
        return [blob[off:off + size] for _, _, off, size, _ in recs]
    return [blob]


def macho_info(img: bytes) -> tuple[int, int, set]:
    """(cputype, filetype, exported symbol names without the leading underscore) of a Mach-O 64."""
    magic, cpu, _, ftype, ncmds, _, _, _ = struct.unpack_from("<8I", img)
    assert magic == 0xFEEDFACF
    off, names = 32, set()
    for _ in range(ncmds):
        cmd, size = struct.unpack_from("<2I", img, off)
        if cmd == LC_SYMTAB:
            symoff, nsyms, stroff, _ = struct.unpack_from("<4I", img, off + 8)
            for k in range(nsyms):
                strx, ntype, _, _, _ = struct.unpack_from("<IBBHQ", img, symoff + 16 * k)
                if ntype & 0xE0 == 0 and ntype & 0x01 and ntype & 0x0E == 0x0E:  # N_EXT, N_SECT
                    name = img[stroff + strx:img.index(b"\0", stroff + strx)].decode()
                    names.add(name[1:] if name.startswith("_") else name)
        off += size
    return cpu, ftype, names


def test_fmi2_darwin64_is_a_universal_dylib_exporting_every_fmi2_function(fmus):
    want = fmi2_cosimulation_functions()
    for fmu in (fmus[0], fmus[2]):
        libs = binaries(fmu)
        assert set(libs) == {native_fmu.platform_folder(), "darwin64"}   # FMI 2: no aarch64 folder
        slices = macho_slices(libs["darwin64"])
        info = [macho_info(s) for s in slices]
        assert sorted(cpu for cpu, _, _ in info) == [MACHO_X86_64, MACHO_ARM64]
        for cpu, ftype, names in info:
            assert ftype == MH_DYLIB
            assert want <= names, sorted(want - names)


def test_fmi3_zig_libraries_have_their_architecture_and_the_linux_exports(fmus, tmp_path):
    libs = binaries(fmus[1])
    assert set(libs) >= {"x86_64-linux", "x86_64-darwin", "aarch64-darwin", "aarch64-linux"}
    host = tmp_path / "host.so"
    host.write_bytes(libs["x86_64-linux"])
    fmi3 = {n for n in so_exports(host) if n.startswith("fmi3")}
    assert len(fmi3) > 30
    assert elf_machine(libs["x86_64-linux"]) == ELF_X86_64
    assert elf_machine(libs["aarch64-linux"]) == ELF_AARCH64
    a64 = tmp_path / "a64.so"
    a64.write_bytes(libs["aarch64-linux"])
    assert so_exports(a64) == so_exports(host)          # only the fmi3* functions, as on x86_64
    for folder, cpu_want in (("x86_64-darwin", MACHO_X86_64), ("aarch64-darwin", MACHO_ARM64)):
        (img,) = macho_slices(libs[folder])
        cpu, ftype, names = macho_info(img)
        assert (cpu, ftype) == (cpu_want, MH_DYLIB)
        assert {n for n in names if n.startswith("fmi")} == fmi3, folder


def test_zig_platform_fmus_validate_clean(fmus):
    from fmpy.validation import validate_fmu
    fmutool = shutil.which("fmutool")
    for fmu, version in zip(fmus, ("2.0", "3.0", "2.0")):
        assert validate_fmu(str(fmu)) == [], fmu
        if fmutool:  # fmu-manipulation-toolbox, the test extra
            r = subprocess.run([fmutool, "-input", str(fmu), "-check"], capture_output=True, text=True,
                               timeout=120)
            text = r.stdout + r.stderr
            assert r.returncode == 0 and f"compliant with FMI-{version}" in text, text
            assert "ERROR" not in text, text


def qemu():
    exe = shutil.which("qemu-aarch64")
    if exe is None:
        pytest.skip("qemu-aarch64 is not installed (apt-get install qemu-user)")
    if not os.path.exists(f"{QEMU_ROOT}/lib/ld-linux-aarch64.so.1"):
        pytest.skip(f"no aarch64 C library under {QEMU_ROOT} (apt-get install libc6-arm64-cross)")
    return exe


def test_aarch64_linux_library_under_qemu_steps_like_the_x86_64_one(fmus, tmp_path):
    """The FMI 3 FMU's aarch64-linux library, loaded by a C host compiled for aarch64 (zig) and
    run by qemu-user, steps through the grip blend as the x86_64-linux library does under the
    same host compiled with gcc (different compilers and FPUs: equal to round-off)."""
    exe = qemu()
    from fmpy import read_model_description
    src = tmp_path / "host3.c"
    src.write_text(PORTABLE_HOST3)
    inc = str(native_fmu.fmi3_headers_dir())
    subprocess.run(["gcc", "-O1", "-I", inc, str(src), "-o", str(tmp_path / "host3"), "-ldl"],
                   check=True, capture_output=True)
    subprocess.run([*platforms.zig_cc(), "-target", "aarch64-linux-gnu", "-O1", "-I", inc, str(src),
                    "-o", str(tmp_path / "host3_a64"), "-ldl"], check=True, capture_output=True)
    d = tmp_path / "fmu"
    with zipfile.ZipFile(fmus[1]) as z:
        z.extractall(d)
    token = read_model_description(str(fmus[1])).instantiationToken
    lib = lambda folder: str(d / "binaries" / folder / "FingerFE_native.so")  # noqa: E731
    n, grip = 200, "17.5"
    ref = subprocess.run([str(tmp_path / "host3"), lib("x86_64-linux"), token, f"{d / 'resources'}/",
                          grip, str(n)], capture_output=True, text=True, timeout=60)
    assert ref.returncode == 0, ref.stderr
    a64 = subprocess.run([exe, "-L", QEMU_ROOT, str(tmp_path / "host3_a64"), lib("aarch64-linux"), token,
                          f"{d / 'resources'}/", grip, str(n)], capture_output=True, text=True, timeout=300)
    assert a64.returncode == 0, a64.stderr[-2000:]
    y_ref, y_a64 = parse(ref.stdout), parse(a64.stdout)
    assert y_ref.shape == y_a64.shape == (n, 13)
    scale = np.abs(y_ref).max(axis=0)
    err = float((np.abs(y_a64 - y_ref) / scale).max())
    print(f"aarch64-linux under qemu vs x86_64-linux: {err:.3g} of scale")
    assert err <= 1e-12
