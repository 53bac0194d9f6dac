"""A paper grip level computed in CI: the coarse preset ramped from rest to 15 N.

Every other 15–50 N state the tests use is a shipped file (``fingervib/preload_states``), so a
regression in the flexion ramp (predictor, cutbacks, contact, the grip root search) would pass
them. Here the ramp runs with the shipped states switched off and its state is compared with the
shipped one of the same cache key. ~165 s of ramp here (25 load steps, 178 Newton iterations,
measured with ``bench/bench_preload.py --preset coarse --grips 15``), so the module runs on its
own xdist worker.
"""
from __future__ import annotations

import pytest

from fe_core.preload import PreloadState
from fingervib.cache import StageCache
from fingervib.config import config_from_dict
from fingervib.stages import mesh as st_mesh
from fingervib.stages import preload as st_preload
from fingervib.stages import shipped as st_shipped


@pytest.fixture(scope="module")
def ramped_15N(tmp_path_factory):
    cfg = config_from_dict({"grip": {"preload": True, "shipped_states": False}})
    root = tmp_path_factory.mktemp("ramp-15N")
    cache = StageCache(root)
    mesh = st_mesh.mesh_stage(cfg, "coarse", root)
    path = st_preload.preload_path(cfg, mesh, "coarse", 15.0, cache)
    ship = st_shipped.shipped_preload_path("coarse", path)
    assert ship.exists(), (f"no shipped coarse 15 N state {ship.name} for the default config: "
                           "the mesh, the preload code or the config changed; regenerate with "
                           "python tests/data/make_preload_states.py")
    state = st_preload.preload_stage(cfg, mesh, "coarse", 15.0, cache)
    return cfg, mesh, cache, state, PreloadState.load(ship)


def test_ramp_from_rest_reaches_15N(ramped_15N):
    cfg, mesh, cache, state, _ = ramped_15N
    # the root search's tolerance on the grip (PreloadParams.grip_rtol, 0.5 %)
    assert state.grip_force_N == pytest.approx(15.0, rel=5e-3)
    assert st_preload.preload_source(cfg, mesh, "coarse", 15.0, cache)["source"] == "computed"
    assert state.max_penetration_m > 0.0 and state.n_in_contact > 0


def test_ramped_state_matches_the_shipped_state(ramped_15N):
    """Peak contact pressure and peak compressive log strain per segment within 2 % of the
    shipped state: the two grips may differ by the root search's 0.5 % and the pressures scale
    with the grip, so 2 % is four times what the tolerance alone can give."""
    *_, state, shipped = ramped_15N
    assert state.grip_force_N == pytest.approx(shipped.grip_force_N, rel=5e-3)
    for k, seg in enumerate(("distal", "middle", "proximal")):
        assert state.max_contact_pressure_Pa[k] == pytest.approx(
            shipped.max_contact_pressure_Pa[k], rel=0.02), seg
        assert state.max_compressive_log_strain_per_segment[k] == pytest.approx(
            shipped.max_compressive_log_strain_per_segment[k], rel=0.02), seg
    assert state.moment_scale_Nm == pytest.approx(shipped.moment_scale_Nm, rel=0.02)


def test_ramped_state_passes_the_check_of_later_uses(ramped_15N):
    """The next run re-checks the computed cache entry against its own recorded residual."""
    cfg, mesh, cache, state, _ = ramped_15N
    st_preload.forget_checks()
    again = st_preload.preload_stage(cfg, mesh, "coarse", 15.0, cache)
    src = st_preload.preload_source(cfg, mesh, "coarse", 15.0, cache)
    assert again.grip_force_N == state.grip_force_N
    assert src["check"]["residual_N"] <= src["check"]["accepted_N"]
    assert src["computed_residual_N"] > 0.0
