"""The native FMUs' win64 binaries (``fmu_src.platforms.TARGETS``): cross-compiled with MinGW-w64
from the same sources, they export the FMI functions and only need system DLLs, and, where Wine
runs, a C host cross-compiled for win64 steps the FMU's DLL to within 1e-12 of scale of the
linux64 library stepped by the same host compiled for linux.

Skips (with the reason) where the cross compiler or Wine is missing: ``.ci/run`` installs the
compiler, not Wine (README, Platforms).
"""
import os
import re
import shutil
import subprocess
import zipfile

import numpy as np
import pytest

from fmu_src import build as build_fmu
from fmu_src import native_fmu, platforms, romdata, statespace_fmu
from fmu_src.stepper import GripStepper
from tests.fmu_src.synthetic_rom import write_modal_integrated_stack

MINGW = platforms.TARGETS["win64"].compilers[0]
pytestmark = [
    pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is not installed"),
    pytest.mark.skipif(shutil.which(MINGW) is None,
                       reason=f"{MINGW} is not installed (apt-get install gcc-mingw-w64-x86-64)"),
]
DT = 5e-5


@pytest.fixture(scope="module")
def stack_path(tmp_path_factory):
    return write_modal_integrated_stack(tmp_path_factory.mktemp("modal") / "modal_stack.npz")


@pytest.fixture(scope="module")
def fmus(stack_path, tmp_path_factory):
    """(FMI 2 FMU, FMI 3 FMU, state-space FMU), each asked for linux64 and win64."""
    out = tmp_path_factory.mktemp("win64")
    stack = romdata.load_rom_stack(stack_path)
    sig = statespace_fmu.Signal
    ss = statespace_fmu.build_statespace_fmu(
        out, "TwoState", [[-1.0, 2.0], [-2.0, -1.0]], [[1.0], [0.0]], [[1.0, 0.0]], [[0.5]],
        [sig("u", "N", "input")], [sig("y", "m", "output")], "test block", platforms=["win64"])
    return (native_fmu.build_native_fmu(stack, out, platforms=["linux64", "win64"]),
            native_fmu.build_native_fmu(stack, out, fmi_version=3, platforms="win64"), ss)


def objdump():
    return shutil.which("x86_64-w64-mingw32-objdump") or pytest.skip("x86_64-w64-mingw32-objdump missing")


def pe_exports_and_imports(dll) -> tuple[set, set]:
    """(exported names, imported DLL names) of a PE file, from ``objdump -p``."""
    text = subprocess.run([objdump(), "-p", str(dll)], capture_output=True, text=True, check=True).stdout
    table = text.split("[Ordinal/Name Pointer] Table", 1)
    exports = set(re.findall(r"^\s*\[\s*\d+\]\s+(\S+)\s*$", table[1].split("\n\n")[0], re.M)) if len(table) > 1 else set()
    imports = set(re.findall(r"DLL Name:\s*(\S+)", text))
    return exports, imports


def fmi2_cosimulation_functions() -> set:
    """Every FMI 2.0 function a co-simulation FMU exports: the standard header's common and
    co-simulation sections (not model exchange)."""
    names, section = set(), None
    for line in (native_fmu.fmi_headers_dir() / "fmi2Functions.h").read_text().splitlines():
        if line.strip() in ("Common Functions", "Functions for FMI2 for Model Exchange",
                            "Functions for FMI2 for Co-Simulation"):
            section = line.strip()
        m = re.match(r"#define (fmi2\w+)\s+fmi2FullName\(\1\)", line)
        if m and section != "Functions for FMI2 for Model Exchange":
            names.add(m.group(1))
    assert len(names) == 34, names  # 25 common + 9 co-simulation
    return names


def so_exports(lib) -> set:
    r = subprocess.run(["nm", "-D", "--defined-only", str(lib)], capture_output=True, text=True, check=True)
    return {line.split()[-1] for line in r.stdout.splitlines() if line.split()[-2:-1] == ["T"]}


def extract(fmu, tmp_path) -> dict:
    """Unzip ``fmu`` into tmp_path / its stem; {platform folder: library path}."""
    d = tmp_path / fmu.stem
    with zipfile.ZipFile(fmu) as z:
        z.extractall(d)
    return {p.parent.name: p for p in (d / "binaries").glob("*/*")}


SYSTEM_DLLS = {"KERNEL32.dll", "msvcrt.dll"}  # on every Windows; no MinGW runtime DLL


def test_fmi2_dlls_export_every_fmi2_function_and_need_only_system_dlls(fmus, tmp_path):
    want = fmi2_cosimulation_functions()
    for fmu in (fmus[0], fmus[2]):
        libs = extract(fmu, tmp_path)
        assert set(libs) == {"linux64", "win64"}, (fmu.name, libs)
        assert libs["win64"].suffix == ".dll"
        exports, imports = pe_exports_and_imports(libs["win64"])
        assert exports == want, (fmu.name, want ^ exports)
        assert imports <= SYSTEM_DLLS, (fmu.name, imports)
        if shutil.which("nm"):  # the same entry points as the linux64 library
            assert {s for s in so_exports(libs["linux64"]) if s.startswith("fmi2")} == want


def test_fmi3_dll_exports_what_the_linux_library_exports(fmus, tmp_path):
    libs = extract(fmus[1], tmp_path)
    assert set(libs) == {"x86_64-linux", "x86_64-windows"}
    exports, imports = pe_exports_and_imports(libs["x86_64-windows"])
    assert "fmi3InstantiateCoSimulation" in exports and "fmi3DoStep" in exports
    assert all(s.startswith("fmi3") for s in exports), exports  # the wrapped fmi2 ones stay inside
    assert imports <= SYSTEM_DLLS, imports
    if shutil.which("nm"):
        assert exports == so_exports(libs["x86_64-linux"])


def test_multi_platform_fmus_validate_clean(fmus):
    from fmpy.validation import validate_fmu
    for fmu in fmus:
        assert validate_fmu(str(fmu)) == [], fmu.name


def test_a_missing_cross_compiler_leaves_win64_out_with_one_line(stack_path, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(platforms.TARGETS, "win64",
                        platforms.Target("win64", "x86_64-windows", ".dll", ("no-such-mingw-gcc",), "install it"))
    monkeypatch.setattr(platforms, "_SAID", set())
    fmu = build_fmu.build_native_fmu(stack_path, tmp_path, platforms=["linux64", "win64"])
    build_fmu.build_native_fmu(stack_path, tmp_path / "again")  # default: cross targets if found
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "no-such-mingw-gcc" in err[0] and "win64" in err[0], err
    with zipfile.ZipFile(fmu) as z:
        assert not any(n.startswith("binaries/win64") for n in z.namelist())
        assert any(n.startswith(f"binaries/{native_fmu.platform_folder()}/") for n in z.namelist())


def test_unknown_platform_is_a_usage_error(stack_path, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        build_fmu.main(["--rom", str(stack_path), "--out", str(tmp_path), "--native", "--platforms", "sparc64"])
    assert exc.value.code == 2 and "choose from" in capsys.readouterr().err
    assert not list(tmp_path.glob("*.fmu"))


# ----------------------------------------------------------------------------------------------
# Under Wine
# ----------------------------------------------------------------------------------------------
#: A minimal FMI 2.0 co-simulation host in C for linux (dlopen) and Windows (LoadLibrary): it
#: steps a fixed input pattern through the grip blend, checks that a step of size -1 is
#: discarded without changing the state, and prints every output with 17 digits.
PORTABLE_HOST = r"""
#include <stdio.h>
#include <stdlib.h>
#include "fmi2Functions.h"
#ifdef _WIN32
#include <windows.h>
#define OPEN(p) ((void *)LoadLibraryA(p))
#define SYM(h, n) ((void *)GetProcAddress((HMODULE)(h), n))
#else
#include <dlfcn.h>
#define OPEN(p) dlopen(p, RTLD_NOW)
#define SYM(h, n) dlsym(h, n)
#endif
static int n_discard_logged = 0;
static void logger(fmi2ComponentEnvironment e, fmi2String n, fmi2Status s, fmi2String c, fmi2String m, ...) {
    if (s == fmi2Discard) n_discard_logged++;
    fprintf(stderr, "[%d] %s\n", (int)s, m);
}
int main(int argc, char **argv) {  /* lib guid resources_uri grip steps */
    void *h = OPEN(argv[1]);
    if (!h) { fprintf(stderr, "cannot load %s\n", argv[1]); return 2; }
    fmi2InstantiateTYPE *inst = (fmi2InstantiateTYPE *)SYM(h, "fmi2Instantiate");
    fmi2SetupExperimentTYPE *setup = (fmi2SetupExperimentTYPE *)SYM(h, "fmi2SetupExperiment");
    fmi2EnterInitializationModeTYPE *enter = (fmi2EnterInitializationModeTYPE *)SYM(h, "fmi2EnterInitializationMode");
    fmi2ExitInitializationModeTYPE *exit_ = (fmi2ExitInitializationModeTYPE *)SYM(h, "fmi2ExitInitializationMode");
    fmi2SetRealTYPE *set = (fmi2SetRealTYPE *)SYM(h, "fmi2SetReal");
    fmi2GetRealTYPE *get = (fmi2GetRealTYPE *)SYM(h, "fmi2GetReal");
    fmi2DoStepTYPE *step = (fmi2DoStepTYPE *)SYM(h, "fmi2DoStep");
    fmi2TerminateTYPE *term = (fmi2TerminateTYPE *)SYM(h, "fmi2Terminate");
    fmi2FreeInstanceTYPE *freei = (fmi2FreeInstanceTYPE *)SYM(h, "fmi2FreeInstance");
    if (!inst || !setup || !enter || !exit_ || !set || !get || !step || !term || !freei) return 6;
    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2Component c = inst("portable_host", fmi2CoSimulation, argv[2], argv[3], &cb, fmi2False, fmi2False);
    if (!c) return 3;
    fmi2ValueReference vr_grip = 6, vin[6] = {0, 1, 2, 3, 4, 5}, vout[13];
    double grip = atof(argv[4]), u[6], y[13];
    int n = atoi(argv[5]), k, i;
    for (i = 0; i < 13; i++) vout[i] = 7 + i;
    if (setup(c, fmi2False, 0.0, 0.0, fmi2False, 0.0) || set(c, &vr_grip, 1, &grip) || enter(c) || exit_(c)) return 4;
    for (k = 0; k < n; k++) {
        for (i = 0; i < 6; i++) u[i] = (double)((k * (i + 3)) % 17) - 8.0;  /* a fixed input pattern */
        if (set(c, vin, 6, u)) return 5;
        if (k == n / 2 && (step(c, k * 5e-5, -1.0, fmi2True) != fmi2Discard || n_discard_logged != 1)) return 7;
        if (step(c, k * 5e-5, 5e-5, fmi2True) || get(c, vout, 13, y)) return 5;
        for (i = 0; i < 13; i++) printf("%.17g%c", y[i], i == 12 ? '\n' : ' ');
    }
    if (term(c)) return 8;
    freei(c);
    return 0;
}
"""

#: The same run through the FMI 3.0 API (the FMI 3 FMU's value references are the FMI 2 ones;
#: its resource location is a plain path, on Windows one with backslashes and a trailing one).
PORTABLE_HOST3 = r"""
#include <stdio.h>
#include <stdlib.h>
#include "fmi3Functions.h"
#ifdef _WIN32
#include <windows.h>
#define OPEN(p) ((void *)LoadLibraryA(p))
#define SYM(h, n) ((void *)GetProcAddress((HMODULE)(h), n))
#else
#include <dlfcn.h>
#define OPEN(p) dlopen(p, RTLD_NOW)
#define SYM(h, n) dlsym(h, n)
#endif
static void logger(fmi3InstanceEnvironment e, fmi3Status s, fmi3String c, fmi3String m) {
    fprintf(stderr, "[%d] %s\n", (int)s, m);
}
int main(int argc, char **argv) {  /* lib token resource_path grip steps */
    void *h = OPEN(argv[1]);
    if (!h) { fprintf(stderr, "cannot load %s\n", argv[1]); return 2; }
    fmi3InstantiateCoSimulationTYPE *inst = (fmi3InstantiateCoSimulationTYPE *)SYM(h, "fmi3InstantiateCoSimulation");
    fmi3EnterInitializationModeTYPE *enter = (fmi3EnterInitializationModeTYPE *)SYM(h, "fmi3EnterInitializationMode");
    fmi3ExitInitializationModeTYPE *exit_ = (fmi3ExitInitializationModeTYPE *)SYM(h, "fmi3ExitInitializationMode");
    fmi3SetFloat64TYPE *set = (fmi3SetFloat64TYPE *)SYM(h, "fmi3SetFloat64");
    fmi3GetFloat64TYPE *get = (fmi3GetFloat64TYPE *)SYM(h, "fmi3GetFloat64");
    fmi3DoStepTYPE *step = (fmi3DoStepTYPE *)SYM(h, "fmi3DoStep");
    fmi3TerminateTYPE *term = (fmi3TerminateTYPE *)SYM(h, "fmi3Terminate");
    fmi3FreeInstanceTYPE *freei = (fmi3FreeInstanceTYPE *)SYM(h, "fmi3FreeInstance");
    if (!inst || !enter || !exit_ || !set || !get || !step || !term || !freei) return 6;
    fmi3Instance c = inst("portable_host3", argv[2], argv[3], fmi3False, fmi3False, fmi3False, fmi3False,
                          NULL, 0, NULL, logger, NULL);
    if (!c) return 3;
    fmi3ValueReference vr_grip = 6, vin[6] = {0, 1, 2, 3, 4, 5}, vout[13];
    double grip = atof(argv[4]), u[6], y[13], last;
    fmi3Boolean ev, stop, early;
    int n = atoi(argv[5]), k, i;
    for (i = 0; i < 13; i++) vout[i] = 7 + i;
    if (set(c, &vr_grip, 1, &grip, 1) || enter(c, fmi3False, 0.0, 0.0, fmi3False, 0.0) || exit_(c)) return 4;
    for (k = 0; k < n; k++) {
        for (i = 0; i < 6; i++) u[i] = (double)((k * (i + 3)) % 17) - 8.0;
        if (set(c, vin, 6, u, 6) || step(c, k * 5e-5, 5e-5, fmi3True, &ev, &stop, &early, &last)
            || get(c, vout, 13, y, 13)) return 5;
        for (i = 0; i < 13; i++) printf("%.17g%c", y[i], i == 12 ? '\n' : ' ');
    }
    if (term(c)) return 8;
    freei(c);
    return 0;
}
"""


def wine():
    """The wine64 loader if it runs here, else skip with the reason."""
    exe = shutil.which("wine64") or shutil.which("wine") or (
        "/usr/lib/wine/wine64" if os.access("/usr/lib/wine/wine64", os.X_OK) else None)
    if exe is None:
        pytest.skip("wine64 is not installed (apt-get install wine64)")
    r = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        pytest.skip(f"{exe} --version failed: {r.stderr.strip()[:200]}")
    return exe


@pytest.fixture
def wine_env(tmp_path):
    """A private Wine prefix, quiet, without the Mono/Gecko installers; its wineserver is
    stopped afterwards."""
    exe = wine()
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "HOME": str(tmp_path),
           "WINEPREFIX": str(tmp_path / "wineprefix"), "WINEDEBUG": "-all",
           "WINEDLLOVERRIDES": "mscoree,mshtml="}
    yield exe, env
    server = shutil.which("wineserver") or os.path.join(os.path.dirname(exe), "wineserver")
    if os.access(server, os.X_OK):
        subprocess.run([server, "-k"], env=env, capture_output=True, timeout=60)


def parse(stdout: str) -> np.ndarray:
    return np.array([[float(v) for v in line.split()] for line in stdout.splitlines() if line.strip()])


def test_win64_dll_under_wine_steps_like_the_linux64_library(stack_path, fmus, tmp_path, wine_env):
    exe_wine, env = wine_env
    inc = str(native_fmu.fmi_headers_dir())
    src = tmp_path / "host.c"
    src.write_text(PORTABLE_HOST)
    subprocess.run(["gcc", "-O1", "-I", inc, str(src), "-o", str(tmp_path / "host"), "-ldl"],
                   check=True, capture_output=True)
    subprocess.run([MINGW, "-O1", "-I", inc, str(src), "-o", str(tmp_path / "host.exe")],
                   check=True, capture_output=True)
    libs = extract(fmus[0], tmp_path)
    res = libs["win64"].parent.parent.parent / "resources"
    from fmpy import read_model_description
    guid = read_model_description(str(fmus[0])).guid
    n, grip = 200, "37.5"  # between two levels: both stepped, outputs blended
    lin = subprocess.run([str(tmp_path / "host"), str(libs["linux64"]), guid, res.as_uri(), grip, str(n)],
                         capture_output=True, text=True, timeout=60)
    assert lin.returncode == 0, lin.stderr
    # Wine maps / to drive Z:, so the resource URI is the one a Windows master would pass
    win_uri = "file:///Z:" + res.as_posix()
    win = subprocess.run([exe_wine, str(tmp_path / "host.exe"), "Z:" + str(libs["win64"]).replace("/", "\\"),
                          guid, win_uri, grip, str(n)], capture_output=True, text=True, timeout=300, env=env)
    assert win.returncode == 0, win.stderr[-2000:]
    y_lin, y_win = parse(lin.stdout), parse(win.stdout)
    assert y_lin.shape == y_win.shape == (n, 13)
    scale = np.abs(y_lin).max(axis=0)
    assert float((np.abs(y_win - y_lin) / scale).max()) <= 1e-12
    # and both are the model: the reference stepper fed the same inputs
    k = np.arange(n)[:, None]
    us = ((k * (np.arange(6) + 3)) % 17 - 8.0).astype(float)
    ref_stepper = GripStepper(romdata.load_rom_stack(stack_path), float(grip))
    ref = np.array([ref_stepper.step(u, DT) for u in us])
    assert float((np.abs(y_win - ref) / np.abs(ref).max(axis=0)).max()) <= 1e-9


def test_fmi3_win64_dll_under_wine_steps_like_the_fmi2_linux64_library(fmus, tmp_path, wine_env):
    """The FMI 3 DLL through the FMI 3 API, given a Windows path (backslashes, a trailing one) as
    its resource location, steps as the FMI 2 linux64 library does, and so does the FMI 3
    x86_64-linux library under the same host compiled for linux."""
    exe_wine, env = wine_env
    src2, src3 = tmp_path / "host.c", tmp_path / "host3.c"
    src2.write_text(PORTABLE_HOST)
    src3.write_text(PORTABLE_HOST3)
    subprocess.run(["gcc", "-O1", "-I", str(native_fmu.fmi_headers_dir()), str(src2), "-o",
                    str(tmp_path / "host"), "-ldl"], check=True, capture_output=True)
    subprocess.run([MINGW, "-O1", "-I", str(native_fmu.fmi3_headers_dir()), str(src3), "-o",
                    str(tmp_path / "host3.exe")], check=True, capture_output=True)
    subprocess.run(["gcc", "-O1", "-I", str(native_fmu.fmi3_headers_dir()), str(src3), "-o",
                    str(tmp_path / "host3"), "-ldl"], check=True, capture_output=True)
    libs2, libs3 = extract(fmus[0], tmp_path), extract(fmus[1], tmp_path)
    res2 = libs2["linux64"].parent.parent.parent / "resources"
    res3 = libs3["x86_64-windows"].parent.parent.parent / "resources"
    from fmpy import read_model_description
    guid = read_model_description(str(fmus[0])).guid
    assert read_model_description(str(fmus[1])).instantiationToken == guid
    n, grip = 200, "17.5"
    lin = subprocess.run([str(tmp_path / "host"), str(libs2["linux64"]), guid, res2.as_uri(), grip, str(n)],
                         capture_output=True, text=True, timeout=60)
    assert lin.returncode == 0, lin.stderr
    lin3 = subprocess.run([str(tmp_path / "host3"), str(libs3["x86_64-linux"]), guid, f"{res3}/", grip, str(n)],
                          capture_output=True, text=True, timeout=60)
    assert lin3.returncode == 0, lin3.stderr
    winpath = lambda p: "Z:" + str(p).replace("/", "\\")  # noqa: E731
    win = subprocess.run([exe_wine, str(tmp_path / "host3.exe"), winpath(libs3["x86_64-windows"]), guid,
                          winpath(res3) + "\\", grip, str(n)], capture_output=True, text=True, timeout=300, env=env)
    assert win.returncode == 0, win.stderr[-2000:]
    y_lin, y_win, y_lin3 = parse(lin.stdout), parse(win.stdout), parse(lin3.stdout)
    assert y_lin.shape == y_win.shape == y_lin3.shape == (n, 13)
    scale = np.abs(y_lin).max(axis=0)
    assert float((np.abs(y_win - y_lin) / scale).max()) <= 1e-12
    assert float((np.abs(y_lin3 - y_lin) / scale).max()) <= 1e-12
