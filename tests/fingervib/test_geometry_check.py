"""Geometry / mesh combinations that crashed gmsh or ran away are refused before meshing,
naming the key and the limit (issue 24, item 7), and a hypothesis property test over the CLI
flags and the geometry/mesh keys: every input is either accepted by the checks or refused in
one line naming the key or flag, with no traceback, in bounded time. What passes the checks
and still fails in gmsh is one line too (MeshError, ``fingervib.stages.mesh``)."""
from __future__ import annotations

import time

import pytest

from fingervib.cli import main


def _refused(tmp_path, capsys, toml: str, verb="mesh"):
    p = tmp_path / "c.toml"
    p.write_text(toml)
    t0 = time.perf_counter()
    code = main([verb, "--preset", "coarse", "--config", str(p), "--out", str(tmp_path / "o"),
                 "--cache-dir", str(tmp_path / "cache")])
    err = capsys.readouterr().err.strip().splitlines()
    assert time.perf_counter() - t0 < 2.0  # refused before gmsh
    return code, err


@pytest.mark.parametrize("toml, key", [
    ("[geometry]\nnail_thickness_m = 0.01\n", "geometry.nail_thickness_m"),
    ("[geometry.distal]\nlength_m = 0.02\nradius_proximal_m = 0.008\nradius_distal_m = 0.007\n"
     "bone_radius_proximal_m = 0.0078\nbone_radius_distal_m = 0.002\n",
     "geometry.distal.bone_radius_proximal_m"),
    ("[mesh.coarse]\nh_m = 0.0002\n", "mesh.coarse.h_m"),
    ("[materials.soft_middle]\nC10_Pa = 0.0\nC01_Pa = 0.0\n", "materials.soft_middle"),
])
def test_inconsistent_geometry_is_refused_before_gmsh(tmp_path, capsys, toml, key):
    code, err = _refused(tmp_path, capsys, toml)
    assert code == 2 and len(err) == 1 and key in err[0], err
    assert not (tmp_path / "cache").exists() and not (tmp_path / "o").exists()


@pytest.mark.parametrize("verb", ["mesh", "sweep"])
def test_a_mesh_gmsh_cannot_make_is_one_line_naming_the_value(tmp_path, capsys, verb):
    """``h_m = 0.05`` is inside its range and passes the checks above, but on a finger of
    ~8 mm radius gmsh's tets are too flat (worst minSICN ~0.13 < the preset's 0.2): a real
    gmsh run (~2 s), its failure one line naming the preset and the value (MeshError, exit
    1), no traceback, nothing in --out, no mesh in the cache."""
    p = tmp_path / "c.toml"
    p.write_text("[mesh.coarse]\nh_m = 0.05\n")
    code = main([verb, "--preset", "coarse", "--config", str(p), "--out", str(tmp_path / "o"),
                 "--cache-dir", str(tmp_path / "cache"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1, err
    assert err[0].startswith(f"fingervib {verb}: MeshError: gmsh could not mesh") and \
        "mesh.coarse.h_m = 0.05" in err[0] and "minSICN" in err[0], err
    assert not (tmp_path / "o").exists()
    assert not [f for f in (tmp_path / "cache").rglob("*") if f.is_file()]


def test_the_shipped_presets_pass():
    from fingervib.config import load_config
    from fingervib.geometry_check import check_geometry, predicted_tets
    c = load_config(None)
    for preset in ("coarse", "default", "fine"):
        check_geometry(c, preset)
    assert predicted_tets(c.geometry, c.mesh.get("coarse")) < 4216  # a lower estimate


hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

_num = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                 st.integers(min_value=-10**30, max_value=10**30))
_keys = {
    "geometry": ["nail_thickness_m", "hct_thickness_m", "handle_radius_m",
                 "covering_thickness_m", "hct_radius_fraction", "nail_length_m"],
    "geometry.distal": ["length_m", "radius_proximal_m", "radius_distal_m",
                        "bone_radius_proximal_m", "bone_radius_distal_m"],
    "mesh.coarse": ["h_m", "nail_h_m", "core_circle_divisions", "contact_distance_m"],
}


def _toml_value(v):
    if isinstance(v, float):
        return {float("inf"): "inf", float("-inf"): "-inf"}.get(v, "nan" if v != v else repr(v))
    return str(v)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(table=st.sampled_from(sorted(_keys)), data=st.data(), value=_num,
       n_freq=st.one_of(st.none(), st.integers(-10**8, 10**8)),
       grips=st.lists(st.floats(5, 70, allow_nan=False), max_size=3))
def test_property_every_input_is_accepted_or_refused_in_one_line(
        tmp_path_factory, monkeypatch, capsys, table, data, value, n_freq, grips):
    """Flags and one geometry/mesh key at a time, fuzzed. The verb itself is replaced by a stub
    (what is checked is everything before it): the run either reaches the stub or is refused
    with exit 2 and one line naming the key or flag; never a traceback, always < 2 s."""
    from fingervib import verbs
    reached = []
    monkeypatch.setattr(verbs, "sweep", lambda config, args: reached.append(1) or 0)
    key = data.draw(st.sampled_from(_keys[table]))
    tmp = tmp_path_factory.mktemp("p")
    conf = tmp / "c.toml"
    conf.write_text(f"[{table}]\n{key} = {_toml_value(value)}\n")
    argv = ["sweep", "--preset", "coarse", "--config", str(conf), "--out", str(tmp / "o"),
            "--cache-dir", str(tmp / "c")]
    if n_freq is not None:
        argv += ["--n-freq", str(n_freq)]
    for g in grips:
        argv += ["--grip", repr(g)]
    t0 = time.perf_counter()
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse: a --grip out of [10, 60]
        code = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert time.perf_counter() - t0 < 2.0
    assert not any("Traceback" in line for line in err)
    if reached:
        assert code == 0
    else:
        assert code == 2, err
        msg = err[-1]
        assert any(w in msg for w in (key, "--n-freq", "grip", "geometry", "mesh.coarse")), msg
