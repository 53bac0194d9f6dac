"""examples/bode_assembled_model.py runs on the coarse preset; its printed |T| at 100 Hz equals
the direct monolithic FE solve within the ROM's stated error."""
from tests.examples.helpers import distal_yy_direct, printed_value, run_example


def test_example_runs_and_matches_direct(tmp_path_factory):
    cache = tmp_path_factory.getbasetemp() / "fingervib-system-cache"  # shared with test_system_model
    out = tmp_path_factory.mktemp("example") / "bode.png"
    value = printed_value(run_example("bode_assembled_model.py", cache, "--out", str(out)),
                          "distal_T_yy_100Hz")
    assert out.stat().st_size > 10_000
    ref, peak = distal_yy_direct(cache)
    assert abs(value - ref) <= 0.01 * max(peak, ref)
