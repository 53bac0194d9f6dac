"""The configuration reproduces the paper's tables and rejects bad values by name."""
import math

import pytest

from fingervib.config import ConfigError, check_grip_level, config_from_dict, load_config


def test_default_reproduces_table_1_and_2():
    c = load_config()
    m = c.materials
    assert m.bone.E_Pa == 17.5e9 and m.bone.nu == 0.3 and m.bone.density_kg_m3 == 2000.0
    assert m.nail.E_Pa == 20.0e9
    assert (m.soft_distal.C10_Pa, m.soft_distal.C11_Pa) == (1704.0, 8160.0)
    assert (m.soft_middle.C10_Pa, m.soft_proximal.C11_Pa) == (1278.0, 6120.0)
    assert m.soft_distal.D1_per_Pa == 1e-9  # 0.001 MPa⁻¹ (documented reading)
    assert m.soft_proximal.density_kg_m3 == 4000.0 and m.soft_middle.density_kg_m3 == 1500.0
    assert m.soft_distal.prony.g == (0.25, 0.13, 0.20)
    assert m.soft_distal.prony.tau_s == (0.01, 0.40, 2.0)
    assert m.soft_distal.rayleigh.beta_s == 0.012 and m.soft_proximal.rayleigh.alpha_per_s == 20.0
    assert (m.hct_dip.E_Pa, m.hct_pip.E_Pa, m.hct_mcp.E_Pa) == (10e6, 4e6, 17.5e6)
    assert m.covering.C10_Pa == 448407.0 and m.covering.C01_Pa == 563.0
    assert m.covering.rayleigh.beta_s == 2.5e-5
    assert c.joints.dip_k_flex_Nm_per_rad == 0.01 and c.joints.mcp_d_abd_Nms_per_rad == 0.05
    assert c.palm_arm.K_ground_N_per_m == (997.0,) * 3
    assert c.palm_arm.D_ground_Ns_per_m == (807.0,) * 3
    assert (c.palm_arm.K_L_N_per_m, c.palm_arm.D_L_Ns_per_m) == (28245.0, 58.3)
    assert c.contact.friction_coefficient == 0.3
    assert c.grip.levels_N == (15.0, 30.0, 50.0)
    assert (c.frequency.f_min_Hz, c.frequency.f_max_Hz) == (10.0, 5000.0)
    assert c.excitation.velocity_amplitude_m_per_s == 0.010


@pytest.mark.parametrize("override, words", [
    ({"materials": {"soft_distal": {"C10_Pa": -3.0}}}, ["materials.soft_distal.C10_Pa", "-3.0", "[0"]),
    ({"grip": {"levels_N": [15.0, 70.0]}}, ["grip.levels_N[1]", "70.0", "60"]),
    ({"frequency": {"n_points": "many"}}, ["frequency.n_points", "'many'"]),
    ({"materials": {"bone": {"nu": math.nan}}}, ["materials.bone.nu", "nan", "not finite"]),
    ({"materials": {"bone": {"E_Pa": math.inf}}}, ["materials.bone.E_Pa", "inf"]),
    ({"palm_arm": {"mass_kg": 0.0}}, ["palm_arm.mass_kg", "0.0", "(0.0001"]),
    ({"colour": "red"}, ["colour", "unknown"]),
    ({"materials": {"nail": {"Young": 1.0}}}, ["Young", "materials.nail"]),
    ({"solver": {"backend": "mumps"}}, ["solver.backend", "mumps", "superlu"]),
    ({"frequency": {"f_min_Hz": 100.0, "f_max_Hz": 50.0}}, ["f_min_Hz", "f_max_Hz"]),
    ({"materials": {"soft_distal": {"prony": {"g": [0.5, 0.4, 0.2]}}}}, ["sum of g_i"]),
    ({"excitation": {"direction": [1.0, 1.0]}}, ["excitation.direction", "3 entries"]),
    ({"geometry": {"hct_radius_fraction": 0.9}}, ["geometry.hct_radius_fraction", "0.9", "0.8]"]),
])
def test_bad_values_are_rejected_by_name(override, words):
    with pytest.raises(ConfigError) as info:
        config_from_dict(override)
    for w in words:
        assert w in str(info.value)


def test_partial_override_keeps_other_defaults(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[materials.soft_distal]\nC10_Pa = 2000.0\n[geometry.distal]\nlength_m = 0.021\n")
    c = load_config(f)
    assert c.materials.soft_distal.C10_Pa == 2000.0
    assert c.materials.soft_distal.C11_Pa == 8160.0  # untouched
    assert c.geometry.distal.length_m == 0.021
    assert c.geometry.middle == load_config().geometry.middle


def test_bad_toml_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[grip\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")


@pytest.mark.parametrize("g", [9.99, 60.01, math.nan, -15.0])
def test_grip_range(g):
    with pytest.raises(ConfigError, match=r"\[10, 60\] N"):
        check_grip_level(g)


def test_grip_range_accepts_bounds():
    assert check_grip_level(10) == 10.0 and check_grip_level(60.0) == 60.0
