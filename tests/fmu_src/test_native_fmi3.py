"""FingerFE_native_fmi3.fmu: the native FMU as FMI 3.0 co-simulation (issue 22 item 4).

The FMI 3 FMU wraps the FMI 2 C implementation (fmu_src/native/fingerfe_native3.c), so the
reference is the FMI 2.0 FMU itself, run by fmpy on the same inputs: the outputs must be equal
bit for bit (the same arithmetic in the same order), checked with a tolerance of 1e-12 of each
output's scale so that a compiler reordering would still be told apart from a wrong mapping.
"""
import ctypes
import shutil
import subprocess
import zipfile

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from fmpy.fmi3 import FMU3Slave
from fmpy.validation import validate_fmu

from fmu_src import native_fmu, romdata
from tests.fmu_src.synthetic_rom import write_synthetic_stack

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is not installed")
DT = 5e-5


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    return romdata.load_rom_stack(write_synthetic_stack(tmp_path_factory.mktemp("rom3") / "syn.npz"))


@pytest.fixture(scope="module")
def fmus(stack, tmp_path_factory):
    out = tmp_path_factory.mktemp("fmi3")
    return (native_fmu.build_native_fmu(stack, out, fmi_version=2),
            native_fmu.build_native_fmu(stack, out, fmi_version=3))


class Messages(list):
    """FMI 3 logMessage callback collecting (status, category, message)."""

    def __call__(self, env, status, category, message):
        self.append((status, category.decode(), message.decode()))


def open3(path, name="f3", log=None):
    md = read_model_description(str(path))
    d = extract(str(path))
    f = FMU3Slave(guid=md.guid, unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier,
                  instanceName=name)
    f.instantiate(logMessage=log)
    return md, f, d


def vrs(md, causality):
    return [v.valueReference for v in md.modelVariables if v.causality == causality]


def run2(path, grip, us, dts):
    md = read_model_description(str(path))
    d = extract(str(path))
    f = FMU2Slave(guid=md.guid, unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier,
                  instanceName="f2")
    f.instantiate()
    f.setupExperiment(startTime=0.0)
    f.enterInitializationMode()
    f.setReal([next(v.valueReference for v in md.modelVariables if v.name == "grip_force_N_static")], [grip])
    f.exitInitializationMode()
    vin, vout = vrs(md, "input"), vrs(md, "output")
    t, ys = 0.0, []
    for u, dt in zip(us, dts):
        f.setReal(vin, list(u))
        f.doStep(t, dt)
        t += dt
        ys.append(f.getReal(vout))
    f.terminate()
    f.freeInstance()
    shutil.rmtree(d, ignore_errors=True)
    return np.array(ys)


def run3(path, grip, us, dts):
    md, f, d = open3(path)
    f.enterInitializationMode(startTime=0.0)
    f.setFloat64([next(v.valueReference for v in md.modelVariables if v.name == "grip_force_N_static")], [grip])
    f.exitInitializationMode()
    vin, vout = vrs(md, "input"), vrs(md, "output")
    t, ys = 0.0, []
    for u, dt in zip(us, dts):
        f.setFloat64(vin, list(u))
        f.doStep(t, dt)
        t += dt
        ys.append(f.getFloat64(vout))
    f.terminate()
    f.freeInstance()
    shutil.rmtree(d, ignore_errors=True)
    return np.array(ys)


def test_fmpy_validate_reports_no_problems(fmus):
    assert validate_fmu(str(fmus[1])) == []


def test_fmutool_check_accepts_fmi3(fmus):
    exe = shutil.which("fmutool")
    if exe is None:
        pytest.skip("fmutool (fmu-manipulation-toolbox) is not installed")
    r = subprocess.run([exe, "-input", str(fmus[1]), "-check"], capture_output=True, text=True, timeout=60)
    text = r.stdout + r.stderr
    assert r.returncode == 0, text
    assert "compliant with FMI-3.0" in text and "No semantic error" in text, text
    assert "ERROR" not in text, text


@pytest.mark.parametrize("grip", [10.0, 22.0, 50.0])  # a level, between two levels, the top level
def test_fmi3_equals_fmi2_on_the_same_inputs(fmus, grip):
    rng = np.random.default_rng(11)
    n = 400
    us = rng.standard_normal((n, 6)) * 20.0
    dts = np.full(n, DT)
    dts[150:220] = 2e-5  # a second discretisation and back to the cached first
    y2 = run2(fmus[0], grip, us, dts)
    y3 = run3(fmus[1], grip, us, dts)
    scale = np.abs(y2).max(axis=0)
    assert np.all(scale > 0)
    assert np.max(np.abs(y3 - y2) / scale) <= 1e-12


def test_model_structure_is_the_fmi2_one_by_value_reference(fmus):
    md2, md3 = (read_model_description(str(f)) for f in fmus)
    vr2 = {v.name: v.valueReference for v in md2.modelVariables}
    vr3 = {v.name: v.valueReference for v in md3.modelVariables}
    assert {k: vr3[k] for k in vr2} == vr2
    assert [v.name for v in md3.modelVariables if v.causality == "independent"] == ["time"]
    for a, b in ((md2.outputs, md3.outputs), (md2.initialUnknowns, md3.initialUnknowns)):
        assert [(u.variable.name, sorted(d.name for d in (u.dependencies or []))) for u in a] == \
               [(u.variable.name, sorted(d.name for d in (u.dependencies or []))) for u in b]
    for u in md3.outputs:  # strictly proper: no output depends on an input
        assert u.dependencies == []


def test_wrong_token_is_refused_with_a_message(fmus):
    md = read_model_description(str(fmus[1]))
    d = extract(str(fmus[1]))
    log = Messages()
    f = FMU3Slave(guid="{not-this-fmu}", unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier,
                  instanceName="bad")
    with pytest.raises(Exception):
        f.instantiate(logMessage=log)
    assert any("does not match" in m for _, _, m in log), log
    shutil.rmtree(d, ignore_errors=True)


def test_nonfinite_input_is_discarded_with_last_successful_time(fmus):
    log = Messages()
    md, f, d = open3(fmus[1], log=log)
    f.enterInitializationMode(startTime=0.0)
    f.exitInitializationMode()
    vin = vrs(md, "input")
    f.setFloat64(vin, [1.0] * len(vin))
    f.doStep(0.0, DT)
    f.setFloat64(vin[:1], [float("nan")])
    fn = f.dll.fmi3DoStep
    flags = [ctypes.c_bool() for _ in range(3)]
    last = ctypes.c_double(-1.0)
    status = fn(f.component, DT, DT, True, *(ctypes.byref(b) for b in flags), ctypes.byref(last))
    assert status == 2  # fmi3Discard
    assert last.value == DT
    assert any(s == 2 and "non-finite" in m for s, _, m in log), log
    f.freeInstance()
    shutil.rmtree(d, ignore_errors=True)


def test_serialized_state_restores_bit_exactly(fmus):
    md, f, d = open3(fmus[1])
    f.enterInitializationMode(startTime=0.0)
    f.exitInitializationMode()
    vin, vout = vrs(md, "input"), vrs(md, "output")
    rng = np.random.default_rng(5)
    us = rng.standard_normal((60, len(vin)))
    for k in range(30):
        f.setFloat64(vin, list(us[k]))
        f.doStep(k * DT, DT)
    blob = f.serializeFMUState(f.getFMUState())
    def rest():
        ys = []
        for k in range(30, 60):
            f.setFloat64(vin, list(us[k]))
            f.doStep(k * DT, DT)
            ys.append(f.getFloat64(vout))
        return np.array(ys)
    a = rest()
    f.setFMUState(f.deserializeFMUState(blob))
    b = rest()
    assert np.array_equal(a, b)
    f.freeInstance()
    shutil.rmtree(d, ignore_errors=True)


def test_ships_sources_build_description_and_standard_fmi3_headers(fmus):
    with zipfile.ZipFile(fmus[1]) as z:
        names = set(z.namelist())
        for h in native_fmu.FMI3_HEADERS:
            assert z.read(f"sources/{h}") == (native_fmu.fmi3_headers_dir() / h).read_bytes()
        assert {"sources/fingerfe_native3.c", "sources/fingerfe_native.c", "sources/fv_common.h",
                "sources/buildDescription.xml"} <= names
        assert b'name="fingerfe_native3.c"' in z.read("sources/buildDescription.xml")
        for info in z.infolist():  # regular-file modes, as the FMI 2 FMU
            assert info.external_attr >> 16 in (native_fmu.ZIP_FILE_MODE, native_fmu.ZIP_EXEC_MODE), info.filename
    try:
        import fmu_manipulation_toolbox
    except ImportError:
        pytest.skip("fmu-manipulation-toolbox is not installed: no second copy to compare with")
    from pathlib import Path
    ref = Path(fmu_manipulation_toolbox.__file__).parent / "resources" / "fmi"
    for h in native_fmu.FMI3_HEADERS:
        assert (native_fmu.fmi3_headers_dir() / h).read_bytes() == (ref / h).read_bytes(), h


def test_only_fmi3_functions_are_exported(fmus, tmp_path):
    with zipfile.ZipFile(fmus[1]) as z:
        lib = next(n for n in z.namelist() if n.startswith("binaries/") and n.endswith(".so"))
        z.extract(lib, tmp_path)
    if shutil.which("nm") is None:
        pytest.skip("nm is not installed")
    r = subprocess.run(["nm", "-D", "--defined-only", str(tmp_path / lib)], capture_output=True, text=True)
    syms = [line.split()[-1] for line in r.stdout.splitlines() if line.split()[-2:-1] == ["T"]]
    assert "fmi3DoStep" in syms and "fmi3InstantiateCoSimulation" in syms
    assert [s for s in syms if not s.startswith("fmi3")] == []


def test_ecospy_runs_the_fmi3_fmu_as_fmpy_runs_the_fmi2_one(fmus):
    """A second FMI 3 host: ecos (ecospy 0.7.2) steps the FMI 3 FMU with the same inputs and
    grip as fmpy steps the FMI 2 one, to 1e-12 of each output's scale. ecospy's library needs
    Intel TBB (libtbb12): without it the import is an OSError, and the test skips."""
    try:
        import ecospy
    except ImportError:
        pytest.skip("ecospy is not installed (pip install ecospy==0.7.2)")
    except OSError as exc:
        pytest.skip(f"ecospy's library does not load ({exc}): apt-get install libtbb12")
    md = read_model_description(str(fmus[1]))
    ins = [v.name for v in md.modelVariables if v.causality == "input"]
    outs = [v.name for v in md.modelVariables if v.causality == "output"]
    n, grip = 300, 22.0
    us = np.random.default_rng(5).standard_normal((n, len(ins)))
    ref = run2(fmus[0], grip, us, np.full(n, DT))
    structure = ecospy.EcosSimulationStructure()
    structure.add_model("finger", str(fmus[1]))
    structure.add_parameter_set("grip", {"finger::grip_force_N_static": grip})
    sim = ecospy.EcosSimulation(structure=structure, step_size=DT)
    try:
        sim.init(parameter_set="grip")
        ys = np.empty((n, len(outs)))
        for k in range(n):
            for name, u in zip(ins, us[k]):
                sim.set_real(f"finger::{name}", float(u))
            sim.step()
            ys[k] = [sim.get_real(f"finger::{o}") for o in outs]
    finally:
        sim.terminate()
        sim.free()
    scale = np.abs(ref).max(axis=0)
    assert float((np.abs(ys - ref) / np.where(scale > 0, scale, 1.0)).max()) <= 1e-12
