"""The rig as FMUs and SSPs (issue 22 item 3): PalmArm.fmu, Shaker.fmu, ShakerDrive.fmu and
HandleSine.fmu (native C state-space FMUs); FingerOnHandle.ssp (finger + palm on a prescribed
handle) and FingerRig.ssp (finger + palm/arm + shaker + excitation) run by libcosim (libcosimpy)
on its own.

References: python-control's / fmu_src.stepper's ZOH of lumped.palm_arm and lumped.shaker for
the block FMUs, fingervib.cosim.SineHandle / SineSignals for the sources; for the libcosim runs
(1) a fixed-step Jacobi master written here over fmpy (libcosim's algorithm: every connection
exchanged once per step with the values at the step's start), (2) fingervib.cosim with
coupling="jacobi" / simulate_jacobi, which the issue asks the SSP to equal within 1e-6 of
scale, and (3) the direct harmonic solve of the same linear rig (python-control's
interconnection of the synthetic ROM, the palm and the shaker, evaluated at iw), which the SSP's
stepped sine must meet within the co-simulation check's tolerance (2 % where |T| >= 2 % of its
peak, fingervib.stages.cosim_check).
"""
import shutil

import numpy as np
import pytest

from fmu_src import native_fmu, romdata, ssp, statespace_fmu
from fmu_src.stepper import zoh
from lumped.palm_arm import PALM_INPUTS, PALM_OUTPUTS, palm_arm_block, palm_arm_matrices
from lumped.params import PalmArmParams
from lumped.shaker import triaxial_shaker_block
from tests.fmu_src.synthetic_rom import write_synthetic_stack

libcosimpy = pytest.importorskip("libcosimpy")
from tests.fmu_src.libcosim_run import rig_lockin, run_libcosim  # noqa: E402

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is not installed")
DT = 5e-5
FREQ = 120.0
PHASOR = [2.0, 1.0j, 0.5]  # handle acceleration per axis, m/s2
GRIP = 22.0                # between the synthetic levels 10 and 30 N
N = 400


VOLTS = [f"shaker_voltage_{a}" for a in "xyz"]
SHAKER = triaxial_shaker_block()


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("rig")
    stack = romdata.load_rom_stack(write_synthetic_stack(out / "syn.npz"))
    return dict(out=out, finger=native_fmu.build_native_fmu(stack, out),
                palm=statespace_fmu.build_palm_arm_fmu(
                    out, palm_arm_matrices(PalmArmParams(), (0.0, 1.0, 0.0)),
                    PALM_INPUTS, PALM_OUTPUTS),
                shaker=statespace_fmu.build_shaker_fmu(
                    out, (SHAKER.A, SHAKER.B, SHAKER.C, SHAKER.D), list(SHAKER.input_labels),
                    list(SHAKER.output_labels)))


def handle_ssp(built, dt):
    src = statespace_fmu.build_sine_source_fmu(built["out"] / f"src_{dt:g}", FREQ, PHASOR, dt)
    return ssp.write_handle_ssp(built["out"] / f"ssp_{dt:g}", built["finger"], built["palm"], src,
                                GRIP, dt)


def drive_volts(freq_hz, direction=(1.0, 1.0, 1.0)):
    """Coil voltage phasors that move the palm-loaded handle with unit acceleration along
    ``direction`` (lumped.shaker.drive_phasors on lumped.interconnect.palm_arm_on_shaker; the
    finger's load makes the real motion differ a little, so the tests measure it)."""
    from lumped.interconnect import palm_arm_on_shaker
    from lumped.shaker import drive_phasors
    w = 2 * np.pi * freq_hz
    target = np.asarray(direction, complex) / np.linalg.norm(direction) / (1j * w)  # velocity
    return drive_phasors(palm_arm_on_shaker(), w, target, VOLTS, [f"handle_vel_{a}" for a in "xyz"])


def rig_ssp(built, freq_hz, dt, grip=GRIP):
    tag = f"{freq_hz:g}_{dt:g}_{grip:g}"
    drive = statespace_fmu.build_shaker_drive_fmu(built["out"] / f"drive_{tag}", freq_hz,
                                                  drive_volts(freq_hz), dt)
    return ssp.write_rig_ssp(built["out"] / f"rig_{tag}", built["finger"], built["palm"],
                             built["shaker"], drive, grip, dt)


def jacobi_fmpy(finger_fmu, dt, n):
    """libcosim's fixed-step algorithm over fmpy: per step, every input takes the value its
    source output had at the step's start; the initialisation transfers the initial outputs."""
    from fingervib.cosim import FingerFmu, SineHandle
    from lumped.palm_arm import PALM_OUTPUTS, palm_arm_matrices
    A, B, C, D = palm_arm_matrices()
    Ad, Bd = zoh(A, B, dt)
    src = SineHandle(FREQ, PHASOR)
    held = src.block(0.0, dt, n)
    sn = list(src.names)
    pick = lambda row, kind: row[[sn.index(f"handle_{kind}_{a}") for a in "xyz"]]  # noqa: E731
    with FingerFmu(finger_fmu) as f:
        f.set_io(f.inputs, f.outputs)
        f.initialize({"grip_force_N_static": GRIP})
        y = f.get_outputs().copy()
        force = [f.outputs.index(f"mcp_force_{a}") for a in "xyz"]
        x = np.zeros(6)
        up = np.concatenate([y[force], pick(held[0], "disp"), pick(held[0], "vel")])
        zp = C @ x + D @ up
        out = []
        for k in range(n):
            u = np.zeros(len(f.inputs))
            for a in "xyz":
                u[f.inputs.index(f"handle_acc_{a}")] = held[k, sn.index(f"handle_acc_{a}")]
                u[f.inputs.index(f"mcp_acc_{a}")] = zp[PALM_OUTPUTS.index(f"palm_acc_{a}")]
            up = np.concatenate([y[force], pick(held[k], "disp"), pick(held[k], "vel")])
            f.set_inputs(u)
            f.do_step(k * dt, dt)
            y = f.get_outputs().copy()
            x = Ad @ x + Bd @ up
            zp = C @ x + D @ up
            out.append(y)
        return np.array(out), list(f.outputs)


def fmutool_check(fmu):
    """``fmutool -check`` (fmu-manipulation-toolbox, the test extra) accepts the FMI 2.0 FMU;
    nothing where fmutool is not installed (test_fmu.py says so with a skip)."""
    import subprocess
    exe = shutil.which("fmutool")
    if exe:
        r = subprocess.run([exe, "-input", str(fmu), "-check"], capture_output=True, text=True, timeout=120)
        text = r.stdout + r.stderr
        assert r.returncode == 0 and "compliant with FMI-2.0" in text, (fmu, text)
        assert "No semantic error" in text and "ERROR" not in text, (fmu, text)


def scaled(y, ref):
    """max |y - ref| relative to each output's largest |ref| (an output that is 0 throughout, such
    as the palm's handle force along the handle axis, must then be 0 to within that number)"""
    scale = np.abs(ref).max(axis=0)
    return float(np.max(np.abs(y - ref) / np.where(scale > 0, scale, 1.0)))


def test_palm_fmu_validates_and_matches_the_zoh_of_lumped_palm_arm(built):
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    from fmpy.validation import validate_fmu
    from lumped.palm_arm import PALM_INPUTS, PALM_OUTPUTS, palm_arm_matrices
    assert validate_fmu(str(built["palm"])) == []
    md = read_model_description(str(built["palm"]))
    assert [v.name for v in md.modelVariables] == PALM_INPUTS + PALM_OUTPUTS
    # palm_acc has feedthrough from mcp_force and the handle motion, palm_disp none
    deps = {u.variable.name: {d.name for d in u.dependencies} for u in md.outputs}
    assert deps["palm_disp_x"] == set() and "mcp_force_x" in deps["palm_acc_x"]
    A, B, C, D = palm_arm_matrices()
    d = extract(str(built["palm"]))
    f = FMU2Slave(guid=md.guid, unzipDirectory=d, modelIdentifier="PalmArm", instanceName="palm")
    f.instantiate()
    f.setupExperiment(startTime=0.0)
    f.enterInitializationMode()
    f.exitInitializationMode()
    us = np.random.default_rng(1).standard_normal((300, 9)) * [1, 1, 1, 1e-3, 1e-3, 1e-3, 0.1, 0.1, 0.1]
    dts = np.full(300, DT)
    dts[100:150] = 2e-5
    x, ys, ref = np.zeros(6), [], []
    for k, (u, dt) in enumerate(zip(us, dts)):
        f.setReal(list(range(9)), list(u))
        f.doStep(float(dts[:k].sum()), dt)
        Ad, Bd = zoh(A, B, dt)
        x = Ad @ x + Bd @ u
        ys.append(f.getReal(list(range(9, 21))))
        ref.append(C @ x + D @ u)
    f.terminate()
    f.freeInstance()
    shutil.rmtree(d, ignore_errors=True)
    assert scaled(np.array(ys), np.array(ref)) <= 1e-12


def test_sine_source_fmu_gives_the_step_averages_of_sinehandle(built, tmp_path):
    from fingervib.cosim import SineHandle
    from fmpy import simulate_fmu
    from fmpy.validation import validate_fmu
    src = statespace_fmu.build_sine_source_fmu(tmp_path, FREQ, PHASOR, DT)
    assert validate_fmu(str(src)) == []
    fmutool_check(src)
    r = simulate_fmu(str(src), stop_time=200 * DT, output_interval=DT)
    ref = SineHandle(FREQ, PHASOR)
    held = ref.block(0.0, DT, len(r))
    y = np.column_stack([r[n] for n in ref.names])
    assert scaled(y, held) <= 1e-12


def test_handle_ssp_runs_in_libcosimpy_and_matches_the_jacobi_fmpy_master(built):
    from fingervib.cosim import FingerFmu, SineHandle, simulate
    pkg = handle_ssp(built, DT)
    ys, names = run_libcosim(pkg, DT, N)["finger"]
    yj, jn = jacobi_fmpy(built["finger"], DT, N)
    yj = yj[:, [jn.index(n) for n in names]]
    # the parameter binding reached the finger: grip_force_N = static grip + dynamic part
    i_tot, i_dyn = names.index("grip_force_N"), names.index("grip_force_dyn_N")
    assert ys[-1, i_tot] == pytest.approx(GRIP + ys[-1, i_dyn], abs=1e-9)
    assert scaled(ys, yj) <= 1e-12
    # the palm loop is closed: the MCP force moves the finger (a run without the palm differs)
    assert np.abs(ys[:, names.index("mcp_force_x")]).max() > 0
    # fingervib.cosim's Jacobi coupling is this algorithm: the 1e-6 of scale
    with FingerFmu(built["finger"]) as f:
        r = simulate(f, SineHandle(FREQ, PHASOR), N * DT, DT, {"grip_force_N_static": GRIP},
                     palm=palm_arm_block(), coupling="jacobi")
        free = simulate(f, SineHandle(FREQ, PHASOR), N * DT, DT, {"grip_force_N_static": GRIP},
                        coupling="jacobi")
    yf = r.y[1:, [r.outputs.index(nm) for nm in names]]
    err = scaled(ys, yf)
    print(f"FingerOnHandle.ssp in libcosim vs fingervib.cosim (jacobi): {err:.3g} of scale")
    assert err <= 1e-6
    assert scaled(free.y[1:, [free.outputs.index(nm) for nm in names]], yf) > 1e-3  # the palm acts


def test_libcosim_handle_rig_converges_to_the_extrapolated_coupling_at_first_order(built):
    from fingervib.cosim import FingerFmu, SineHandle, simulate
    from lumped.palm_arm import palm_arm_block
    errs = []
    for dt in (DT, DT / 2):
        n = int(round(N * DT / dt))
        ys, names = run_libcosim(handle_ssp(built, dt), dt, n)["finger"]
        with FingerFmu(built["finger"]) as f:
            r = simulate(f, SineHandle(FREQ, PHASOR), n * dt, dt, {"grip_force_N_static": GRIP},
                         palm=palm_arm_block())
        yf = r.y[1:, [r.outputs.index(nm) for nm in names]]
        s = int(round(DT / dt))  # compare at the coarse step's communication points
        errs.append(scaled(ys[s - 1::s], yf[s - 1::s]))
    print(f"libcosim vs fingervib.cosim, max error / scale: dt = {DT:g}: {errs[0]:.3g}, "
          f"dt = {DT / 2:g}: {errs[1]:.3g}")
    # one-step-delayed (Jacobi) exchange vs mid-step extrapolation: the error halves with dt
    assert 0.4 <= errs[1] / errs[0] <= 0.6


def test_shaker_and_drive_fmus_validate_and_match_lumped_shaker(built, tmp_path):
    from fmpy import read_model_description, simulate_fmu
    from fmpy.validation import validate_fmu
    from fingervib.cosim import SineSignals
    assert validate_fmu(str(built["shaker"])) == []
    md = read_model_description(str(built["shaker"]))
    assert [v.name for v in md.modelVariables] == list(SHAKER.input_labels) + list(SHAKER.output_labels)
    deps = {u.variable.name: {d.name for d in u.dependencies} for u in md.outputs}
    # acceleration: feedthrough 1/m from the external force only; displacement, velocity: none
    assert deps["handle_acc_x"] == {"handle_ext_force_x"} and deps["handle_disp_y"] == set()
    units = {v.name: (v.unit, v.declaredType) for v in md.modelVariables}
    assert units["shaker_voltage_x"][0] == "V" and units["coil_current_z"][0] == "A"
    us = np.random.default_rng(2).standard_normal((300, 6)) * [1, 1, 1, 0.1, 0.1, 0.1]
    t = DT * np.arange(300)
    sig = np.zeros(300, dtype=[("time", float)] + [(n, float) for n in SHAKER.input_labels])
    sig["time"] = t
    for j, n in enumerate(SHAKER.input_labels):
        sig[n] = us[:, j]
    # fmpy's master holds the inputs at the communication points: the ZOH reference
    r = simulate_fmu(str(built["shaker"]), stop_time=float(t[-1]), step_size=DT, output_interval=DT,
                     input=sig, output=list(SHAKER.output_labels))
    Ad, Bd = zoh(SHAKER.A, SHAKER.B, DT)
    x, ref = np.zeros(9), []
    for k in range(len(r) - 1):
        x = Ad @ x + Bd @ us[k]
        ref.append(SHAKER.C @ x + SHAKER.D @ us[k])
    y = np.column_stack([r[n] for n in SHAKER.output_labels])[1:]
    assert scaled(y, np.array(ref)) <= 1e-12
    volts = drive_volts(150.0)
    drive = statespace_fmu.build_shaker_drive_fmu(tmp_path, 150.0, volts, DT)
    assert validate_fmu(str(drive)) == []
    r = simulate_fmu(str(drive), stop_time=200 * DT, output_interval=DT)
    held = SineSignals(150.0, volts, VOLTS).block(0.0, DT, len(r))
    assert scaled(np.column_stack([r[n] for n in VOLTS]), held) <= 1e-12


def rig_jacobi(built, freq_hz, dt, n, grip=GRIP, palm=True):
    """fingervib.cosim's Jacobi master on the rig of FingerRig.ssp (lumped blocks, fmpy)."""
    from fingervib.cosim import FingerFmu, SineSignals, simulate_jacobi
    blocks = {"palm": palm_arm_block(), "shaker": SHAKER}
    conns = ssp.rig_connections()
    if not palm:  # the palm's loads left out: neither the MCP loop nor the handle links
        conns = [c for c in conns if "palm" not in (c[0], c[2])]
    with FingerFmu(built["finger"]) as f:
        return simulate_jacobi(f, SineSignals(freq_hz, drive_volts(freq_hz), VOLTS), n * dt, dt,
                               {"grip_force_N_static": grip}, blocks, conns)


def test_rig_ssp_with_shaker_runs_in_libcosimpy_and_equals_fingervib_cosim(built):
    """FingerRig.ssp (finger + palm/arm + shaker + coil-voltage excitation) loaded and run by
    libcosim alone equals fingervib.cosim's Jacobi master over fmpy within the issue's 1e-6 of
    each output's scale (finger and shaker outputs alike)."""
    pkg = rig_ssp(built, FREQ, DT)
    n = 2 * N
    r = rig_jacobi(built, FREQ, DT, n)
    errs = {}
    runs = run_libcosim(pkg, DT, n, ("finger", "shaker", "palm"))
    for element, (ys, names) in runs.items():
        ref = r.values[element][1:, [r.names[element].index(nm) for nm in names]]
        errs[element] = scaled(ys, ref)
    print("FingerRig.ssp in libcosim vs fingervib.cosim.simulate_jacobi, max error / scale:",
          {k: f"{v:.3g}" for k, v in errs.items()})
    assert max(errs.values()) <= 1e-6
    # every block acts: the handle moves, the palm loads the shaker and holds the MCP joint
    assert np.abs(r["shaker", "handle_acc_x"]).max() > 0.5
    free = rig_jacobi(built, FREQ, DT, n, palm=False)
    assert scaled(free.values["finger"], r.values["finger"]) > 1e-3
    assert scaled(free.values["shaker"][:, :9], r.values["shaker"][:, :9]) > 1e-3


def lockin_libcosim(built, freq_hz, dt_max, settle_s, grip):
    """Stepped sine on FingerRig.ssp in libcosim: phasors of the finger's outputs and the
    shaker's over a whole-period window after ``settle_s``."""
    from lumped.signals import whole_period_window
    _, n_win, dt = whole_period_window(freq_hz, dt_max, 4, 0.02)
    n_settle = int(np.ceil(settle_s / (n_win * dt))) * n_win
    return rig_lockin(rig_ssp(built, freq_hz, dt, grip), freq_hz, dt, n_settle, n_win)


def test_rig_ssp_stepped_sine_matches_the_direct_harmonic_solve(built):
    """The SSP's steady state against the direct harmonic solve of the same linear rig (the
    synthetic ROM, lumped.palm_arm and lumped.shaker joined by python-control and evaluated at
    iw under the same coil voltages): eq. 7's T = |segment acc| / |handle acc| within the
    co-simulation check's 2 % (fingervib.stages.cosim_check: where |T| >= 2 % of its peak,
    which every point here is); the handle acceleration itself within 2 %."""
    import control as ct
    from tests.fmu_src.synthetic_rom import chain_model
    grip = 30.0  # a level of the synthetic stack: the reference needs no blend
    A, B, C, fin, fout = chain_model(grip)
    finger = ct.ss(A, B, C, 0, inputs=fin, outputs=fout, name="finger")
    names = lambda p: [f"{p}_{a}" for a in "xyz"]  # noqa: E731
    glue = ct.ss(np.zeros((0, 0)), np.zeros((0, 6)), np.zeros((6, 0)), np.eye(6),
                 inputs=names("palm_acc") + names("palm_force_on_handle"),
                 outputs=names("mcp_acc") + names("handle_ext_force"), name="glue")
    rig = ct.interconnect([finger, palm_arm_block(name="palm"), SHAKER, glue], inputs=VOLTS,
                          outputs=fout + names("handle_acc"), check_unused=False)
    assert np.max(np.linalg.eigvals(rig.A).real) < 0
    segs = [f"{s}_acc_{a}" for s in ("distal", "middle", "proximal") for a in "xyz"]
    for f in (60.0, 250.0):
        G = np.asarray(rig(2j * np.pi * f)).reshape(rig.noutputs, rig.ninputs)
        ref = G @ drive_volts(f)
        ref_seg = {nm: ref[fout.index(nm)] for nm in segs}
        ref_hand = ref[len(fout):]
        seg, hand = lockin_libcosim(built, f, DT, 0.5, grip)
        h = np.array([hand[n] for n in names("handle_acc")])
        assert np.linalg.norm(h - ref_hand) <= 0.02 * np.linalg.norm(ref_hand), (f, h, ref_hand)
        for s in ("distal", "middle", "proximal"):
            v = np.array([seg[f"{s}_acc_{a}"] for a in "xyz"])
            vr = np.array([ref_seg[f"{s}_acc_{a}"] for a in "xyz"])
            T, Tr = np.linalg.norm(v) / np.linalg.norm(h), np.linalg.norm(vr) / np.linalg.norm(ref_hand)
            print(f"{f:g} Hz {s}: T_ssp {T:.5g}, T_direct {Tr:.5g}, rel {abs(T - Tr) / Tr:.3g}")
            assert abs(T - Tr) <= 0.02 * Tr, (f, s, T, Tr)


def test_build_fmu_py_writes_the_rig_and_libcosim_runs_it_at_the_configured_velocity(built, tmp_path):
    """``python build_fmu.py --out DIR`` (the design card's entry point) writes the rig FMUs and
    FingerRig.ssp beside the finger's; every FMU validates (fmpy; the rig's also ``fmutool
    -check`` where fmu-manipulation-toolbox is installed: the test extra);
    libcosim runs the SSP alone and the handle moves at the configured 10 mm/s per axis (the
    drive is computed for the palm-loaded shaker, without the finger: within 5 %)."""
    import os
    import subprocess
    import sys
    from pathlib import Path
    from fmpy.validation import validate_fmu
    from lumped.signals import whole_period_phasors
    root = Path(__file__).resolve().parents[2]
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(root), OPENBLAS_NUM_THREADS="1")
    r = subprocess.run([sys.executable, str(root / "build_fmu.py"), "--rom", str(built["out"] / "syn.npz"),
                        "--out", str(out), "--platforms", native_fmu.platform_folder(),
                        "--rig-freq", "125"], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    fmus = sorted(p.name for p in out.glob("*.fmu"))
    assert fmus == ["FingerFE.fmu", "FingerFE_native.fmu", "PalmArm.fmu", "Shaker.fmu", "ShakerDrive.fmu"]
    for name in fmus:
        assert validate_fmu(str(out / name)) == [], name
        if name not in ("FingerFE.fmu", "FingerFE_native.fmu"):  # those: test_fmu.py
            fmutool_check(out / name)
    from fmu_src.build import RIG_DT
    dt, f = RIG_DT, 125.0
    n_settle, n_win = 16000, 6400    # 0.2 s, then 10 whole periods
    ys, names = run_libcosim(out / "FingerRig.ssp", dt, n_settle + n_win, ("shaker",))["shaker"]
    t = dt * np.arange(1, n_settle + n_win + 1)[n_settle:]
    v = whole_period_phasors(t, ys[n_settle:, [names.index(f"handle_vel_{a}") for a in "xyz"]], f)
    assert np.all(np.abs(np.abs(v) - 0.010) <= 0.05 * 0.010), v


def _ecospy():
    """ecospy, or a skip naming why not: its library needs Intel TBB (Debian ``libtbb12``),
    without which the import fails with an OSError, not an ImportError."""
    try:
        import ecospy
    except ImportError:
        pytest.skip("ecospy is not installed (pip install ecospy==0.7.2)")
    except OSError as exc:
        pytest.skip(f"ecospy's library does not load ({exc}): apt-get install libtbb12")
    return ecospy


def run_ecospy(ssp_path, dt, n, names, parameter_set="static_grip"):
    """The finger's ``names`` after each of n steps, ecospy (ecos) running the SSP on its own;
    ecos applies a parameter set when it is named at init (the SSP's ``static_grip``)."""
    ecospy = _ecospy()
    sim = ecospy.EcosSimulation(step_size=dt, ssp_path=str(ssp_path))
    try:
        sim.init(parameter_set=parameter_set)
        ys = np.empty((n, len(names)))
        for k in range(n):
            sim.step()
            ys[k] = [sim.get_real(f"finger::{nm}") for nm in names]
    finally:
        sim.terminate()
        sim.free()
    return ys


def test_rig_ssp_runs_in_ecospy_and_equals_fingervib_cosim(built):
    """The same FingerRig.ssp in a second engine, ecos (ecospy 0.7.2), also equals
    fingervib.cosim's Jacobi master within the issue's 1e-6 of scale."""
    _ecospy()
    pkg = rig_ssp(built, FREQ, DT)
    r = rig_jacobi(built, FREQ, DT, N)
    names = r.names["finger"]
    ys = run_ecospy(pkg, DT, N, names)
    err = scaled(ys, r.values["finger"][1:])
    print(f"FingerRig.ssp in ecospy vs fingervib.cosim.simulate_jacobi: {err:.3g} of scale")
    assert err <= 1e-6
    assert ys[-1, names.index("grip_force_N")] == pytest.approx(GRIP, abs=0.1)  # the binding


def test_pythonfmu_finger_in_libcosim_and_ecospy_equals_fingervib_cosim(built, tmp_path):
    """FingerFE.fmu (pythonfmu, behind its C guard) in place of the native finger in
    FingerOnHandle.ssp: libcosim and ecos run it in this process (which has libpython, numpy
    and scipy: what the FMU needs) and equal fingervib.cosim (Jacobi) over fmpy on the same FMU."""
    from fingervib.cosim import FingerFmu, SineHandle, simulate
    from fmu_src import build as fmu_build
    finger = fmu_build.build_fmu(built["out"] / "syn.npz", tmp_path)
    src = statespace_fmu.build_sine_source_fmu(tmp_path / "src", FREQ, PHASOR, DT)
    pkg = ssp.write_handle_ssp(tmp_path / "ssp", finger, built["palm"], src, GRIP, DT)
    n = N // 2
    with FingerFmu(finger) as f:
        r = simulate(f, SineHandle(FREQ, PHASOR), n * DT, DT, {"grip_force_N_static": GRIP},
                     palm=palm_arm_block(), coupling="jacobi")
    ys, names = run_libcosim(pkg, DT, n)["finger"]
    ref = r.y[1:, [r.outputs.index(nm) for nm in names]]
    assert scaled(ys, ref) <= 1e-6
    ye = run_ecospy(pkg, DT, n, names)
    assert scaled(ye, ref) <= 1e-6


def test_stepped_sine_with_jacobi_coupling_is_what_libcosim_measures_on_the_ssp(built):
    """fingervib.cosim.stepped_sine(coupling="jacobi") (the measurement behind the co-simulation
    check, palm loop closed) and the same lock-in on FingerOnHandle.ssp run by libcosim for as
    many steps give the same phasors: within 1e-6 of the largest. At 125 Hz the whole-period
    window's step is 50 us exactly: libcosim's clock counts whole nanoseconds
    (libcosim_run.libcosim_step), and a rounded step would drift the phase (0.3 % at 150 Hz)."""
    from fingervib.cosim import FingerFmu, stepped_sine
    from lumped.signals import whole_period_phasors, whole_period_window
    f = 125.0
    with FingerFmu(built["finger"]) as fm:
        res = stepped_sine(fm, [f], "x", parameters={"grip_force_N_static": GRIP}, dt=DT,
                           palm=palm_arm_block(), coupling="jacobi", rtol=1e-6, max_settle_s=0.5)
    _, n_win, dt = whole_period_window(f, DT, 4, 0.02)
    assert dt * 1e9 == round(dt * 1e9)
    n_settle = int(round(res.settle_s[0] / dt))
    src = statespace_fmu.build_sine_source_fmu(built["out"] / "src_sine", f, [1.0, 0.0, 0.0], dt)
    pkg = ssp.write_handle_ssp(built["out"] / "ssp_sine", built["finger"], built["palm"], src, GRIP, dt)
    ys, names = run_libcosim(pkg, dt, n_settle + n_win)["finger"]
    t = dt * np.arange(1, n_settle + n_win + 1)[n_settle:]
    H = whole_period_phasors(t, ys[n_settle:], f)
    ref = np.array([res.output(nm)[0] for nm in names])
    seg = [i for i, nm in enumerate(names) if nm.endswith("_x") and "acc" in nm]
    err = np.max(np.abs(H - ref)[seg]) / np.max(np.abs(ref[seg]))
    print(f"stepped_sine(jacobi) vs libcosim on the SSP: {err:.3g} of the largest segment phasor")
    assert err <= 1e-6
