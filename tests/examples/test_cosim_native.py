"""examples/cosim_native_fmu.py runs on the coarse preset; its co-simulated |T| at 100 Hz equals
the direct monolithic FE solve within the ROM's stated error (ROM 0.14 % of peak on this ROM,
the 50 µs coupling step ~0.1 % of peak at 1 kHz and less at 100 Hz; bound 1 % as the Bode
example's)."""
import shutil

import pytest

from tests.examples.helpers import distal_yy_direct, printed_value, run_example


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is not installed")
def test_native_cosim_example_matches_direct(tmp_path_factory):
    cache = tmp_path_factory.getbasetemp() / "fingervib-system-cache"  # shared with the Bode example
    out = tmp_path_factory.mktemp("example_native")
    value = printed_value(run_example("cosim_native_fmu.py", cache, "--out", str(out)),
                          "distal_T_yy_100Hz_cosim")
    assert (out / "FingerFE_native.fmu").exists()
    ref, peak = distal_yy_direct(cache)
    assert abs(value - ref) <= 0.01 * max(peak, ref), (value, ref, peak)
