"""What only the native (C) FMU has to show; the FMI behaviour both FMUs share is in test_fmu.py.

References: ``fmu_src.stepper.GripStepper`` (scipy's expm of the augmented system, exact
integrators) for the stepping, python-control / direct evaluation for the block-diagonal form.
"""
import shutil
import zipfile

import numpy as np
import pytest
import scipy.linalg

from fmu_src import build as build_fmu
from fingervib.cosim import CosimError, FingerFmu
from fmu_src import native_fmu, platforms, romdata
from fmu_src.stepper import GripStepper
from tests.fmu_src.synthetic_rom import write_modal_integrated_stack

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is not installed")
DT = 5e-5


@pytest.fixture(scope="module")
def modal_stack_path(tmp_path_factory):
    return write_modal_integrated_stack(tmp_path_factory.mktemp("modal") / "modal_stack.npz")


@pytest.fixture(scope="module")
def modal_fmu(modal_stack_path, tmp_path_factory):
    return build_fmu.build_fmu(modal_stack_path, tmp_path_factory.mktemp("native"), native=True)


def run(fmu, grip, us, dts):
    fmu.initialize({"grip_force_N_static": grip})
    t, out = 0.0, []
    for u, dt in zip(us, dts):
        fmu.set_inputs(u)
        fmu.do_step(t, dt)
        t += dt
        out.append(fmu.get_outputs().copy())
    return np.array(out)


def scaled_error(y, ref):
    """max |y - ref| relative to each output's largest |ref|"""
    return float((np.abs(y - ref) / np.abs(ref).max(axis=0)).max())


@pytest.mark.parametrize("grip", [10.0, 17.5, 30.0, 42.0, 50.0])
def test_integrated_inputs_and_grip_blend_match_the_reference_stepper(modal_stack_path, modal_fmu, grip):
    # the finger ROMs' structure: acc/vel/disp triples integrated exactly inside the FMU, D on
    # vel/disp, 1x1, 2x2 and dense 3x3 blocks; between levels the convex output blend
    stack = romdata.load_rom_stack(modal_stack_path)
    rng = np.random.default_rng(7)
    us = rng.standard_normal((500, 6)) * 50.0
    dts = np.full(500, DT)
    dts[200:300] = 2e-5  # a change of step size and back: a new discretisation, then the cache
    ref_stepper = GripStepper(stack, grip)
    ref = np.array([ref_stepper.step(u, dt) for u, dt in zip(us, dts)])
    with FingerFmu(modal_fmu, "modal") as f:
        y = run(f, grip, us, dts)
        total = f.get(["grip_force_N"])[0]
    assert scaled_error(y[:, :13], ref) <= 1e-9
    assert total == pytest.approx(grip + y[-1, 9], rel=0, abs=1e-12 * max(1.0, abs(total)))


def test_step_sizes_equal_within_1e_9_share_a_discretisation(modal_fmu):
    us = np.random.default_rng(8).standard_normal((50, 6))
    with FingerFmu(modal_fmu, "dt") as f:
        a = run(f, 30.0, us, np.full(50, DT))
        b = run(f, 30.0, us, DT * (1 + 1e-12 * np.arange(50)))  # fmpy-like jitter in the last bits
        c = run(f, 30.0, us, np.full(50, DT * (1 + 1e-6)))      # a different step size
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_block_diagonal_form_by_permutation_is_exact():
    rng = np.random.default_rng(3)
    blocks = [rng.standard_normal((s, s)) - 3 * np.eye(s) for s in (2, 1, 3, 2)]
    A0 = scipy.linalg.block_diag(*blocks)
    perm = rng.permutation(A0.shape[0])  # interleave the blocks' states
    A, B, C = A0[np.ix_(perm, perm)], rng.standard_normal((8, 2)), rng.standard_normal((3, 8))
    Ab, Bb, Cb, sizes = native_fmu.block_diagonal_form(A, B, C)
    assert sorted(sizes) == [1, 2, 2, 3]
    o = 0
    for s in sizes:  # nothing outside the blocks
        assert not np.any(Ab[o:o + s, o + s:]) and not np.any(Ab[o + s:, o:o + s])
        o += s
    s = 2j * np.pi * 37.0  # the transfer function is unchanged, to the last bit up to summation order
    H = C @ np.linalg.solve(s * np.eye(8) - A, B)
    Hb = Cb @ np.linalg.solve(s * np.eye(8) - Ab, Bb)
    np.testing.assert_allclose(Hb, H, rtol=1e-13, atol=0)


def test_large_coupled_block_goes_to_modal_form_or_is_refused():
    rng = np.random.default_rng(4)
    n = native_fmu.MAX_BLOCK + 6
    Q = np.linalg.qr(rng.standard_normal((n, n)))[0]
    lam = np.concatenate([-np.linspace(1, 50, n // 2) + 1j * np.linspace(10, 900, n // 2)])
    blocks = [np.array([[l.real, l.imag], [-l.imag, l.real]]) for l in lam]
    A = Q @ scipy.linalg.block_diag(*blocks) @ Q.T  # dense, well-conditioned eigenvectors
    B, C = rng.standard_normal((n, 3)), rng.standard_normal((4, n))
    Ab, Bb, Cb, sizes = native_fmu.block_diagonal_form(A, B, C)
    assert max(sizes) <= 2 and sum(sizes) == n
    for f in (3.0, 80.0, 140.0):
        s = 2j * np.pi * f
        H = C @ np.linalg.solve(s * np.eye(n) - A, B)
        Hb = Cb @ np.linalg.solve(s * np.eye(n) - Ab, Bb)
        np.testing.assert_allclose(Hb, H, rtol=1e-8, atol=1e-10 * np.abs(H).max())
    # a Jordan chain (defective eigenvalue) has no well-conditioned modal basis: refused
    J = -np.eye(n) + np.diag(np.full(n - 1, 1.0), 1)
    with pytest.raises(native_fmu.NativeBuildError, match="ill-conditioned"):
        native_fmu.block_diagonal_form(J, B, C)


def test_guid_is_a_hash_of_the_model_data(modal_stack_path, tmp_path):
    stack = romdata.load_rom_stack(modal_stack_path)
    d1, g1 = native_fmu.native_data(stack)
    d2, g2 = native_fmu.native_data(stack)
    assert (d1, g1) == (d2, g2)
    sub = romdata.validate(stack.A[:2], stack.B[:2], stack.C[:2], stack.D[:2], stack.grip_levels_N[:2],
                           stack.input_names, stack.output_names, integrated_inputs=stack.integrated_inputs)
    assert native_fmu.native_data(sub)[1] != g1


def _with_resource(fmu, tmp_path, data):
    bad = tmp_path / fmu.name
    with zipfile.ZipFile(fmu) as zin, zipfile.ZipFile(bad, "w") as zout:
        for item in zin.infolist():
            payload = zin.read(item.filename)
            if item.filename == f"resources/{native_fmu.DATA_FILE}":
                payload = data(payload)
            zout.writestr(item, payload)
    return bad


@pytest.mark.parametrize("corrupt", [lambda b: b[: len(b) // 2], lambda b: b"XXXXXXXX" + b[8:],
                                     lambda b: b + b"\0"])
def test_corrupt_data_fails_instantiation_with_a_message(modal_fmu, tmp_path, corrupt):
    bad = _with_resource(modal_fmu, tmp_path, corrupt)
    with pytest.raises(CosimError, match="cannot instantiate.*corrupt or of another format"):
        FingerFmu(bad, "corrupt")


def test_deserialising_another_fmus_state_is_refused(modal_fmu, tmp_path):
    from tests.fmu_src.synthetic_rom import write_synthetic_stack
    other = build_fmu.build_fmu(write_synthetic_stack(tmp_path / "s.npz"), tmp_path, native=True)
    with FingerFmu(other, "other") as fo, FingerFmu(modal_fmu, "mine") as fm:
        fo.initialize({"grip_force_N_static": 30.0})
        blob = fo.serialize_state(fo.get_state())
        fm.initialize({"grip_force_N_static": 30.0})
        with pytest.raises(Exception):
            fm.deserialize_state(blob)
        assert any("does not fit this FMU" in m[2] for m in fm.messages)


def test_state_restores_across_grip_levels(modal_fmu):
    # a state saved at one grip, restored into an instance initialised at another: the model
    # follows the state (as the pythonfmu slave's does)
    us = np.random.default_rng(9).standard_normal((60, 6))
    with FingerFmu(modal_fmu, "g") as f:
        run(f, 22.0, us[:30], np.full(30, DT))
        s = f.get_state()
        tail = run_from(f, us[30:], 30)
        run(f, 45.0, us[:5], np.full(5, DT))
        f.set_state(s)
        again = run_from(f, us[30:], 30)
        f.free_state(s)
    assert np.array_equal(tail, again)


def run_from(f, us, k0):
    out = []
    for k, u in enumerate(us):
        f.set_inputs(u)
        f.do_step((k0 + k) * DT, DT)
        out.append(f.get_outputs().copy())
    return np.array(out)


def test_huge_step_is_discarded_and_the_instance_stays_usable(modal_fmu):
    with FingerFmu(modal_fmu, "huge") as f:
        f.initialize({"grip_force_N_static": 30.0})
        f.set_inputs([1e300] * 6)
        with pytest.raises(CosimError, match="discard"):
            f.do_step(0.0, 1e3)  # x grows like the integrators: d = a h^2/2 overflows
        assert any("not finite" in m[2] or "overflows" in m[2] for m in f.messages)
        f.set_inputs([1.0] * 6)
        f.do_step(0.0, DT)
        assert np.isfinite(f.get_outputs()).all()


def test_no_compiler_is_a_clear_build_error(modal_stack_path, tmp_path, monkeypatch):
    monkeypatch.setattr(platforms.shutil, "which", lambda name: None)
    with pytest.raises(build_fmu.BuildError, match="no C compiler"):
        build_fmu.build_fmu(modal_stack_path, tmp_path, native=True)
    assert not list(tmp_path.glob("*.fmu"))


def test_fmu_ships_its_sources(modal_fmu):
    with zipfile.ZipFile(modal_fmu) as z:
        names = set(z.namelist())
    assert {"sources/fingerfe_native.c", "sources/fv_common.h", "sources/fmi2Functions.h",
            "modelDescription.xml", f"resources/{native_fmu.DATA_FILE}"} <= names
    assert any(n.startswith("binaries/") and n.endswith((".so", ".dll", ".dylib")) for n in names)
    assert not any(n.endswith(".py") for n in names)  # no Python inside


C_HOST = r"""
/* A minimal FMI 2.0 co-simulation host in C: no Python anywhere in the process. */
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include "fmi2Functions.h"
static void logger(fmi2ComponentEnvironment e, fmi2String n, fmi2Status s, fmi2String c, fmi2String m, ...) {
    fprintf(stderr, "[%d] %s\n", (int)s, m);
}
int main(int argc, char **argv) {  /* lib guid resources_uri grip steps */
    void *h = dlopen(argv[1], RTLD_NOW);
    if (!h) { fprintf(stderr, "%s\n", dlerror()); return 2; }
    fmi2InstantiateTYPE *inst = (fmi2InstantiateTYPE *)dlsym(h, "fmi2Instantiate");
    fmi2SetupExperimentTYPE *setup = (fmi2SetupExperimentTYPE *)dlsym(h, "fmi2SetupExperiment");
    fmi2EnterInitializationModeTYPE *enter = (fmi2EnterInitializationModeTYPE *)dlsym(h, "fmi2EnterInitializationMode");
    fmi2ExitInitializationModeTYPE *exit_ = (fmi2ExitInitializationModeTYPE *)dlsym(h, "fmi2ExitInitializationMode");
    fmi2SetRealTYPE *set = (fmi2SetRealTYPE *)dlsym(h, "fmi2SetReal");
    fmi2GetRealTYPE *get = (fmi2GetRealTYPE *)dlsym(h, "fmi2GetReal");
    fmi2DoStepTYPE *step = (fmi2DoStepTYPE *)dlsym(h, "fmi2DoStep");
    fmi2FreeInstanceTYPE *freei = (fmi2FreeInstanceTYPE *)dlsym(h, "fmi2FreeInstance");
    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2Component c = inst("c_host", fmi2CoSimulation, argv[2], argv[3], &cb, fmi2False, fmi2False);
    if (!c) return 3;
    fmi2ValueReference vr_grip = 6, vin[6] = {0, 1, 2, 3, 4, 5}, vout[13];
    double grip = atof(argv[4]), u[6], y[13];
    int n = atoi(argv[5]), k, i;
    for (i = 0; i < 13; i++) vout[i] = 7 + i;
    if (setup(c, fmi2False, 0.0, 0.0, fmi2False, 0.0) || set(c, &vr_grip, 1, &grip) || enter(c) || exit_(c)) return 4;
    for (k = 0; k < n; k++) {
        for (i = 0; i < 6; i++) u[i] = (double)((k * (i + 3)) % 17) - 8.0;  /* a fixed input pattern */
        if (set(c, vin, 6, u) || step(c, k * 5e-5, 5e-5, fmi2True) || get(c, vout, 13, y)) return 5;
        for (i = 0; i < 13; i++) printf("%.17g%c", y[i], i == 12 ? '\n' : ' ');
    }
    freei(c);
    return 0;
}
"""


def test_a_c_program_without_python_runs_the_fmu(modal_stack_path, modal_fmu, tmp_path):
    """'Loads in non-Python FMI tools': a C host (dlopen, FMI 2.0 calls) steps the FMU; its
    outputs match the reference stepper fed the same inputs."""
    import subprocess
    from fmu_src.native_fmu import fmi_headers_dir
    src, exe = tmp_path / "host.c", tmp_path / "host"
    src.write_text(C_HOST)
    subprocess.run(["gcc", "-O1", "-I", str(fmi_headers_dir()), str(src), "-o", str(exe), "-ldl"],
                   check=True, capture_output=True)
    unz = tmp_path / "fmu"
    with zipfile.ZipFile(modal_fmu) as z:
        z.extractall(unz)
    lib = next((unz / "binaries" / native_fmu.platform_folder()).glob("FingerFE_native.*"))  # not win64's
    from fmpy import read_model_description
    guid = read_model_description(str(modal_fmu)).guid
    n = 300
    r = subprocess.run([str(exe), str(lib), guid, (unz / "resources").as_uri(), "37.5", str(n)],
                       capture_output=True, text=True, timeout=60, env={"PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    y = np.array([[float(v) for v in line.split()] for line in r.stdout.splitlines()])
    k = np.arange(n)[:, None]
    us = ((k * (np.arange(6) + 3)) % 17 - 8.0).astype(float)
    ref_stepper = GripStepper(romdata.load_rom_stack(modal_stack_path), 37.5)
    ref = np.array([ref_stepper.step(u, DT) for u in us])
    assert y.shape == ref.shape
    assert scaled_error(y, ref) <= 1e-9


@pytest.mark.skipif(shutil.which("cmake") is None, reason="cmake is not installed")
def test_sources_rebuild_the_binary_with_fmpy(modal_fmu, tmp_path):
    """The FMU's sources/ and SourceFiles are complete: fmpy's build_platform_binary (CMake)
    compiles them into a binary that steps exactly like the shipped one."""
    from fmpy.build import build_platform_binary
    unz = tmp_path / "unz"
    with zipfile.ZipFile(modal_fmu) as z:
        z.extractall(unz)
    shutil.rmtree(unz / "binaries")
    (tmp_path / "build").mkdir()
    build_platform_binary(str(unz.resolve()), build_dir=str(tmp_path / "build"))
    rebuilt = tmp_path / "rebuilt.fmu"
    with zipfile.ZipFile(rebuilt, "w") as z:
        for p in unz.rglob("*"):
            if p.is_file():
                z.write(p, p.relative_to(unz).as_posix())
    us = np.random.default_rng(11).standard_normal((200, 6))
    with FingerFmu(rebuilt, "rebuilt") as fr, FingerFmu(modal_fmu, "shipped") as fs:
        a, b = run(fr, 33.0, us, np.full(200, DT)), run(fs, 33.0, us, np.full(200, DT))
    assert scaled_error(a, b) <= 1e-12  # another compiler flag set may round differently


def test_zip_entries_have_regular_file_modes(modal_fmu):
    """unzip applies the stored modes: 0600 without file-type bits made an FMU unpacked by one
    user unreadable for another. Every entry: a regular file, world-readable; the library also
    executable."""
    import stat
    with zipfile.ZipFile(modal_fmu) as z:
        infos = z.infolist()
    assert infos
    for info in infos:
        mode = info.external_attr >> 16
        assert info.create_system == 3 and stat.S_ISREG(mode), (info.filename, oct(mode))
        want = 0o755 if info.filename.startswith("binaries/") else 0o644
        assert stat.S_IMODE(mode) == want, (info.filename, oct(mode))


def test_standard_headers_make_the_function_prefix_work(tmp_path):
    """Compiled with -DFMI2_FUNCTION_PREFIX=abc_ (as tools that link several source FMUs do),
    every FMI function the C source defines carries the prefix; without it the plain names are
    exported. fmpy's modified fmi2Functions.h fails this (its fmi2FullName ignores the prefix)."""
    import subprocess
    hdr = native_fmu.fmi_headers_dir()

    def defined_fmi_symbols(*flags):
        obj = tmp_path / f"o{len(flags)}.o"
        subprocess.run(["gcc", "-c", "-std=c99", "-Wall", "-Wextra", "-Werror", "-Wno-unused-parameter",
                        *flags, "-I", str(hdr), str(native_fmu.C_SOURCE), "-o", str(obj)],
                       check=True, capture_output=True, text=True)
        nm = subprocess.run(["nm", "-g", "--defined-only", str(obj)], check=True,
                            capture_output=True, text=True).stdout
        return {line.split()[-1] for line in nm.splitlines() if "fmi2" in line}

    plain = defined_fmi_symbols()
    assert "fmi2DoStep" in plain and len(plain) == 34  # the 25 common + 9 co-simulation functions
    prefixed = defined_fmi_symbols("-DFMI2_FUNCTION_PREFIX=abc_")
    assert prefixed == {"abc_" + s for s in plain}


def test_shipped_headers_are_the_standard_ones(modal_fmu):
    """Byte for byte the headers in fmu_src/native (what sources/ ships), and where
    fmu-manipulation-toolbox is installed, its copies of the standard headers."""
    with zipfile.ZipFile(modal_fmu) as z:
        for h in native_fmu.FMI2_HEADERS:
            assert z.read(f"sources/{h}") == (native_fmu.fmi_headers_dir() / h).read_bytes()
    try:
        import fmu_manipulation_toolbox
    except ImportError:
        pytest.skip("fmu-manipulation-toolbox is not installed: no second copy to compare with")
    from pathlib import Path
    ref = Path(fmu_manipulation_toolbox.__file__).parent / "resources" / "fmi"
    for h in native_fmu.FMI2_HEADERS:
        assert (native_fmu.fmi_headers_dir() / h).read_bytes() == (ref / h).read_bytes(), h
