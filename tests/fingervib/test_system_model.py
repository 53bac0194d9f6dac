"""FE finger → ROM → FMU → co-simulation → python-control assembly (fingervib.system_model).

The FE tests use the coarse preset and the linear (unpreloaded) finger as the model factory;
the ROM is built once per session into a cache shared with tests/examples (same basetemp)."""
import math

import numpy as np
import pytest

from fe_core.harmonic import solve_harmonic, transmissibility
from fingervib import system_model as sm
from fingervib.outputs import figures as figures
from fe_core import geometry as geometry
from fingervib.stages import cosim_check as st_cosim
from fingervib.stages import fmu as st_fmu
from fingervib.stages import mesh as st_mesh
from fingervib.stages import rom as st_rom
from fingervib.cache import StageCache
from fingervib.config import load_config
from fmu_src import romdata
from fmu_src.stepper import GripStepper

GRIP = 30.0
COSIM_FREQS = np.array([25.0, 60.0, 150.0, 400.0, 900.0])


# ----------------------------------------------------------------------------------------------
# integrated inputs in romdata and the stepper (synthetic, fast)

def _kinematic_stack(tmp_path, ku=3.0, kv=0.5):
    """One input channel a; ROM y = ku·u + kv·v + x with x' = −x + a (stable)."""
    A, B = np.array([[-1.0]]), np.array([[0.0, 0.0, 1.0]])
    C, D = np.array([[1.0]]), np.array([[ku, kv, 0.0]])
    return romdata.save_rom_stack(tmp_path / "k.npz", [A], [B], [C], [1.0],
                                  ["handle_disp_x", "handle_vel_x", "handle_acc_x"], ["mcp_force_x"],
                                  D=[D], integrated_inputs=[("handle_acc_x", "handle_vel_x", "handle_disp_x")])


def test_stepper_integrates_held_acceleration_exactly(tmp_path):
    ku, kv, a0, dt, n = 3.0, 0.5, 2.0, 1e-3, 500
    stack = romdata.load_rom_stack(_kinematic_stack(tmp_path, ku, kv))
    assert stack.external_inputs == ("handle_acc_x",)
    st = GripStepper(stack, 1.0)
    assert st.input_names == ("handle_acc_x",)
    for _ in range(n):
        y = st.step([a0], dt)
    t = n * dt
    x = a0 * (1 - math.exp(-t))
    assert y[0] == pytest.approx(ku * a0 * t**2 / 2 + kv * a0 * t + x, rel=1e-12)
    assert st.get_state().size == 3  # ROM state + v + u


def test_romdata_integrated_inputs_contract(tmp_path):
    path = _kinematic_stack(tmp_path)
    with np.load(path) as z:
        assert int(z["format_version"]) == 2 and z["integrated_inputs"].shape == (1, 3)
    A, B, C = np.array([[-1.0]]), np.array([[0.0, 0.0, 1.0]]), np.array([[1.0]])
    names = ["handle_disp_x", "handle_vel_x", "handle_acc_x"]
    with pytest.raises(romdata.RomDataError, match="strictly proper"):  # D on the external acc
        romdata.save_rom_stack(tmp_path / "b.npz", [A], [B], [C], [1.0], names, ["y"],
                               D=[np.array([[0.0, 0.0, 1.0]])],
                               integrated_inputs=[("handle_acc_x", "handle_vel_x", "handle_disp_x")])
    with pytest.raises(romdata.RomDataError, match="3 input names"):
        romdata.save_rom_stack(tmp_path / "c.npz", [A], [B], [C], [1.0], names, ["y"],
                               integrated_inputs=[("handle_acc_x", "nope", "handle_disp_x")])


# ----------------------------------------------------------------------------------------------
# The coarse FE finger

@pytest.fixture(scope="module")
def fe(tmp_path_factory):
    cfg = load_config()
    base = tmp_path_factory.getbasetemp()
    cache = StageCache(base / "fingervib-system-cache")
    mesh = st_mesh.mesh_stage(cfg, "coarse", base / "fingervib-system-cache")
    factory = lambda: st_mesh.linear_model_stage(cfg, mesh, "coarse")  # noqa: E731
    rom = st_rom.rom_stage(cfg, "coarse", GRIP, cache, factory, recipe=mesh.content_hash())
    mono = factory()
    return cfg, mesh, mono, rom


@pytest.fixture(scope="module")
def direct(fe):
    """Direct monolithic sweep (finger + palm in one FE system) at the co-sim frequencies and
    at three fresh frequencies for the ROM check."""
    _, _, mono, _ = fe
    f = np.concatenate([COSIM_FREQS, [33.3, 271.0, 3333.0]])
    return solve_harmonic(mono, f, progress=False)


def test_rom_meets_issue_targets_on_unfitted_solves(fe):
    _, _, _, rom = fe
    err = rom.error_pct
    assert err["10_1000Hz"] <= 1.0 and err["1_5kHz"] <= 3.0, err
    assert rom.converged
    assert not set(np.round(rom.holdout_freqs_hz, 9)) & set(np.round(rom.sample_freqs_hz, 9))
    # stable, and the FMU contract (strictly proper in the external acceleration inputs)
    assert np.max(np.linalg.eigvals(rom.A).real) < 0
    acc = [rom.input_names.index(n) for n in sm.ACC_INPUTS]
    assert not np.any(rom.D[:, acc])


def test_rom_key_holds_the_sampling_method_and_tolerance():
    import dataclasses
    cfg = load_config()

    def key(method, tol):
        c = dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, rom_sampling=method,
                                                                rb_tolerance=tol))
        return st_rom.RomInput(preset="coarse", grip_N=GRIP, recipe=None, model_inputs={},
                               reductor={}, sampling=st_rom.rom_sampling_inputs(c)).key()
    assert len({key("direct", 5e-4), key("reduced_basis", 5e-4), key("reduced_basis", 1e-4)}) == 3
    assert key("direct", 5e-4) == key("direct", 1e-4)   # a direct solve has no tolerance


@pytest.fixture(scope="module")
def fe_rb(fe, tmp_path_factory):
    """The same linear coarse finger's ROM with ``[solver] rom_sampling = "reduced_basis"``."""
    import dataclasses
    cfg, mesh, mono, _ = fe
    cfg = dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver,
                                                              rom_sampling="reduced_basis"))
    cache = StageCache(tmp_path_factory.getbasetemp() / "fingervib-system-cache")
    factory = lambda: st_mesh.linear_model_stage(cfg, mesh, "coarse")  # noqa: E731
    rom = st_rom.rom_stage(cfg, "coarse", GRIP, cache, factory, recipe=mesh.content_hash())
    return cfg, mesh, mono, rom


def _error_pct_on_fresh_direct_solves(cfg, mono, rom, f):
    """The ROM's error (its measure, % of peak) per frequency against direct split solves."""
    from fe_core.rom import curve_peaks
    from fe_core.split import split_finger_model
    used = np.concatenate([rom.sample_freqs_hz, rom.holdout_freqs_hz])
    assert np.min(np.abs(np.log(f[:, None] / used[used > 0][None]))) > 1e-3
    split = split_finger_model(mono, cfg.palm_arm.mass_kg)
    try:
        G_ref = sm.per_acceleration_direct(split.responses(f), f)
    finally:
        split.release_solver()
    G = sm.fmu_transfer(rom, f)
    peaks = np.maximum(curve_peaks(sm.fmu_transfer(rom, np.geomspace(10, 5000, 600)),
                                   sm.INPUT_GROUPS), curve_peaks(G_ref, sm.INPUT_GROUPS))
    return (np.abs(G - G_ref) / peaks * 100).max(axis=(1, 2))


@pytest.mark.slow
def test_rom_from_direct_samples_meets_targets_on_fresh_direct_solves(fe):
    """The default ``rom_sampling = "direct"``: 108 direct solves, and the ROM meets its
    targets (BANDS: 1 % / 3 % of peak) at frequencies the fit and its validation never used."""
    cfg, _, mono, rom = fe
    assert rom.meta["sampling"]["method"] == "direct"
    assert rom.meta["n_direct_solves"] == rom.n_solves >= 100
    f = np.array([41.3, 133.0, 388.0, 871.0, 2222.0, 4321.0])
    err = _error_pct_on_fresh_direct_solves(cfg, mono, rom, f)
    lo = f <= 1000
    assert err[lo].max() <= 1.0 and err[~lo].max() <= 3.0, err


@pytest.mark.slow
def test_rom_from_reduced_basis_samples_meets_targets_on_fresh_direct_solves(fe_rb):
    """``rom_sampling = "reduced_basis"`` samples the split finger's per-band reduced bases: a handful of direct solves (DC and the validation rounds), and the ROM
    meets its targets against direct solves at frequencies neither the fit, its hold-outs nor
    its validation used."""
    cfg, _, mono, rom = fe_rb
    smp = rom.meta["sampling"]
    assert smp["method"] == "reduced_basis"
    assert smp["n_direct_solves"] <= 1 + sm.N_VALIDATION["reduced_basis"] * rom.meta["validation_rounds"]
    assert smp["n_reduced_samples"] >= 80 and smp["factorisations"] < 30
    assert len(smp["band_basis_sizes"]) == len(sm.ROM_RB_BANDS["edges_hz"]) - 1
    assert rom.meta["validation"]["reduced_basis_check"]["n_freqs"] >= 100
    f = np.array([41.3, 133.0, 388.0, 871.0, 2222.0, 4321.0])
    err = _error_pct_on_fresh_direct_solves(cfg, mono, rom, f)
    lo = f <= 1000
    assert err[lo].max() <= 1.0 and err[~lo].max() <= 3.0, err   # the ROM's targets (BANDS)


def test_assembled_bode_matches_monolithic_direct_solve(fe, direct):
    """python-control interconnection (ROM + lumped palm/arm + handle kinematics) against the
    monolithic FE solve: within the ROM's stated error (% of each output's peak over the handle
    vector, the ROM's measure)."""
    cfg, _, _, rom = fe
    sys = sm.assembled_statespace(rom, cfg)
    assert sys.ninputs == 3 and "distal_acc_x" in sys.output_labels
    err = sm.assembled_error_pct_of_peak(sys, direct)
    lo = direct.freqs_Hz <= 1000
    # the palm loop reshapes the finger's curve errors a little (measured 0.78 % at 60 Hz with
    # 0.78 % stated): allow 25 % on top of the stated figure
    assert err[lo].max() <= rom.error_pct["10_1000Hz"] * 1.25, err[lo].max()
    assert err[~lo].max() <= rom.error_pct["1_5kHz"] * 1.25, err[~lo].max()


@pytest.fixture(scope="module")
def fmu_path(fe, tmp_path_factory):
    _, _, _, rom = fe
    d = tmp_path_factory.mktemp("finger_fmu")
    stack = st_rom.rom_stack_file({GRIP: rom}, d / "stack.npz")
    return st_fmu.fmu_stage(stack, d)


def test_fmu_exposes_only_acceleration_inputs(fmu_path):
    from fmpy import read_model_description
    md = read_model_description(str(fmu_path))
    ins = [v.name for v in md.modelVariables if v.causality == "input"]
    outs = [v.name for v in md.modelVariables if v.causality == "output"]
    assert ins == list(sm.ACC_INPUTS)
    assert set(sm.OUTPUTS) <= set(outs) and "grip_force_N" in outs


def test_cosim_matches_monolithic_direct(fe, direct, fmu_path):
    """fmpy stepped-sine co-simulation (FMU + lumped palm/arm exchanging MCP acceleration and
    force, 50 µs step) against the monolithic direct solve: ≤ 2 % relative where |T| ≥ 2 % of
    its peak. Near 1 kHz the unpreloaded coarse finger's T is ~1 % of its peak, where the ROM's
    %-of-peak error bounds it. The co-simulation reproduces the interconnected ROM
    (python-control) to 2 %: explicit MCP coupling at 20 kHz (measured 1.4 % at 400 Hz on the
    proximal segment, 0.36 % at a 25 µs step)."""
    cfg, _, _, rom = fe
    e = np.asarray(cfg.excitation.direction, complex)
    k = np.arange(COSIM_FREQS.size)
    T = {s: transmissibility(direct.point(s)[k], e) for s in geometry.SEGMENTS}
    from lumped.palm_arm import link_direction_from_point
    link = link_direction_from_point(rom.meta["palm_point_m"])
    res = st_cosim.cosim_check(fmu_path, cfg, GRIP, T, COSIM_FREQS, link_direction=link)
    assert res["converged"].all()
    G = sm.transmissibility_channels(sm.assembled_statespace(rom, cfg, link_direction=link), COSIM_FREQS)
    for i, s in enumerate(geometry.SEGMENTS):
        Tc, Td = res["T_cosim"][s], T[s]
        Tb = transmissibility(G[:, 3 * i:3 * i + 3, :], e)
        assert np.all(np.abs(Tc - Tb) <= 0.02 * Tb), (s, Tc, Tb)
        big = Td >= 0.02 * Td.max()
        assert np.all(np.abs(Tc - Td)[big] <= 0.02 * Td[big]), (s, Tc, Td)
        assert np.all(np.abs(Tc - Td) <= 0.01 * rom.error_pct["10_1000Hz"] * 1.25 * Td.max()
                      + np.abs(Tc - Tb))


def test_rig_ssp_in_libcosim_matches_the_monolithic_direct_solve(fe, direct, tmp_path):
    """FingerRig.ssp (the FE finger's native FMU + palm/arm + shaker + coil-voltage excitation,
    fmu_src.ssp) stepped-sine in libcosim alone against the monolithic FE direct solve (finger
    + palm in one FE system, prescribed handle motion) under the handle acceleration the
    shaker produced, h: T_ssp = |segment acc| / |h| against |H_direct h| / |h| (eq. 7's T for
    the excitation h), within the co-simulation check's tolerance: 2 % where |T| >= 2 % of the
    curve's peak (the peak from the python-control assembly over 10-5000 Hz; the check takes it
    from the sweep), and everywhere the ROM's %-of-peak error plus the coupling's own
    (measured against the interconnected ROM under the same voltages). Step 12.5 us: libcosim
    exchanges once per step (Jacobi), which at 50 us puts the proximal and middle curves 2-3 %
    off at 25-150 Hz (measured; first order in the step, fmu_src.ssp)."""
    pytest.importorskip("libcosimpy")
    import shutil
    if shutil.which("gcc") is None:
        pytest.skip("gcc is not installed")
    from fmu_src import native_fmu, ssp, statespace_fmu
    from lumped.interconnect import palm_arm_on_shaker
    from lumped.palm_arm import PALM_INPUTS, PALM_OUTPUTS, link_direction_from_point, palm_arm_matrices
    from lumped.shaker import drive_phasors, triaxial_shaker_block
    from lumped.signals import whole_period_window
    from tests.fmu_src.libcosim_run import rig_lockin
    cfg, _, _, rom = fe
    link = link_direction_from_point(rom.meta["palm_point_m"])
    stack = romdata.load_rom_stack(st_rom.rom_stack_file({GRIP: rom}, tmp_path / "stack.npz"))
    host = native_fmu.platform_folder()
    finger = native_fmu.build_native_fmu(stack, tmp_path, platforms=host)
    palm = statespace_fmu.build_palm_arm_fmu(tmp_path, palm_arm_matrices(cfg.palm_arm, link),
                                             PALM_INPUTS, PALM_OUTPUTS, platforms=host)
    sh = triaxial_shaker_block(cfg.shaker)
    shaker = statespace_fmu.build_shaker_fmu(tmp_path, (sh.A, sh.B, sh.C, sh.D), list(sh.input_labels),
                                             list(sh.output_labels), platforms=host)
    loaded = palm_arm_on_shaker(cfg.palm_arm, cfg.shaker, link)
    e = np.asarray(cfg.excitation.direction, complex)
    volts, accs = [f"shaker_voltage_{a}" for a in "xyz"], [f"handle_acc_{a}" for a in "xyz"]
    # the interconnected ROM (+ palm + shaker, python-control) under the same voltages: the
    # co-simulation's own reference, and the curves' peaks
    asm = sm.assembled_statespace(rom, cfg, shaker=True, link_direction=link)
    Gp = sm.transmissibility_channels(sm.assembled_statespace(rom, cfg, link_direction=link),
                                      np.geomspace(10.0, 5000.0, 400))
    peaks = {s: float(transmissibility(Gp[:, 3 * i:3 * i + 3, :], e).max())
             for i, s in enumerate(geometry.SEGMENTS)}
    k_direct = list(direct.freqs_Hz).index
    worst = {}
    for f in COSIM_FREQS:
        w = 2 * np.pi * f
        V = drive_phasors(loaded, w, e / (1j * w), volts, [f"handle_vel_{a}" for a in "xyz"])
        _, n_win, dt = whole_period_window(f, 12.5e-6, 4, 0.02)
        n_settle = int(np.ceil(0.25 / (n_win * dt))) * n_win
        drive = statespace_fmu.build_shaker_drive_fmu(tmp_path / f"d{f:g}", f, V, dt, platforms=host)
        pkg = ssp.write_rig_ssp(tmp_path / f"r{f:g}", finger, palm, shaker, drive, GRIP, dt)
        seg, hand = rig_lockin(pkg, f, dt, n_settle, n_win)
        h = np.array([hand[a] for a in accs])
        assert abs(np.linalg.norm(h) / np.linalg.norm(e) - 1) <= 0.02   # the drive did its job
        Ga = np.asarray(asm(1j * w)).reshape(asm.noutputs, asm.ninputs) @ V
        hb = Ga[[asm.output_labels.index(a) for a in accs]]
        for s in geometry.SEGMENTS:
            v = np.array([seg[f"{s}_acc_{a}"] for a in "xyz"])
            Td = np.linalg.norm(direct.point(s)[k_direct(f)] @ h) / np.linalg.norm(h)
            vb = Ga[[asm.output_labels.index(f"{s}_acc_{a}") for a in "xyz"]]
            T, Tb = np.linalg.norm(v) / np.linalg.norm(h), np.linalg.norm(vb) / np.linalg.norm(hb)
            worst[(f, s)] = abs(T - Td) / Td
            if Td >= 0.02 * peaks[s]:
                assert abs(T - Td) <= 0.02 * Td, (f, s, T, Td)
            assert abs(T - Td) <= 0.01 * rom.error_pct["10_1000Hz"] * 1.25 * peaks[s] + abs(T - Tb), (f, s)
    print("FingerRig.ssp (FE ROM) in libcosim vs the monolithic direct solve, |dT|/T:",
          {f"{f:g} {s}": round(float(v), 4) for (f, s), v in worst.items()})


def test_channel_responses_equal_python_controls_evaluation():
    """The eigendecomposition behind the Bode PNG against python-control's own evaluation of
    the SISO channels (a random stable 60-state system), to 1e-10 of the largest value."""
    import control as ct
    rng = np.random.default_rng(7)
    base = ct.rss(60, 3, 2, strictly_proper=True)
    A = base.A - 0.05 * np.eye(60)            # keep every pole off the imaginary axis
    sys = ct.ss(A, base.B, base.C, rng.normal(size=(3, 2)), inputs=["a", "b"],
                outputs=["p", "q", "r"])
    f = np.geomspace(1e-3, 10.0, 40)
    G = sm.channel_responses(sys, f, [("a", "q"), ("b", "r"), ("b", "p")])
    ref = np.stack([sys[o, i](2j * np.pi * f).ravel() for o, i in ((1, 0), (2, 1), (0, 1))], 1)
    np.testing.assert_allclose(G, ref, rtol=0, atol=1e-10 * np.abs(ref).max())


def test_bode_png_written(fe, tmp_path):
    cfg, _, _, rom = fe
    p = figures.assembled_bode_png(sm.assembled_statespace(rom, cfg), tmp_path / "bode.png")
    assert p.stat().st_size > 10_000
