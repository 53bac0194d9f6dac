"""The CLI: help for every verb, honest failure of verbs not built yet."""
import subprocess
import sys

import pytest

from fingervib.cli import EXIT_NOT_IMPLEMENTED, EXIT_USAGE, VERBS, main


def test_top_level_help(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for verb in VERBS:
        assert verb in out


@pytest.mark.parametrize("verb", list(VERBS))
def test_verb_help_shows_an_example(verb, capsys):
    with pytest.raises(SystemExit) as e:
        main([verb, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "example:" in out and f"fingervib {verb}" in out
    assert "--preset" in out and "--config" in out and "--out" in out


def test_unimplemented_verb_fails_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["calibrate", "--out", str(out)])
    assert code == EXIT_NOT_IMPLEMENTED
    assert "not implemented" in capsys.readouterr().err
    assert not out.exists()


def test_bad_grip_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as e:
        main(["sweep", "--grip", "75"])
    assert e.value.code == EXIT_USAGE
    assert "[10, 60] N" in capsys.readouterr().err


def test_bad_config_file_is_one_clear_line(tmp_path, capsys):
    f = tmp_path / "c.toml"
    f.write_text("[palm_arm]\nmass_kg = -1.0\n")
    code = main(["calibrate", "--config", str(f)])
    assert code == EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "palm_arm.mass_kg" in err[0]


@pytest.mark.parametrize("module", ["fingervib.cli", "fingervib"])
def test_console_script_entry_point_runs(module):
    r = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and "fingervib" in r.stdout


def test_progress_shows_fe_core_info_once_and_quiet_hides_it(capsys):
    """The preload's load-step lines (fe_core INFO) reach the CLI user; scikit-fem's do not,
    and repeated main() calls in one process do not stack handlers."""
    import logging

    from fingervib.cli import disable_progress, enable_progress

    for _ in range(2):
        h = enable_progress(quiet=False)
        logging.getLogger("fe_core.preload").info("ψ %.4f rad", 0.25)
        logging.getLogger("fingervib.system_model").info("ROM validation round 0")
        logging.getLogger("skfem.assembly").info("Initializing CellBasis")
        disable_progress(h)
    err = capsys.readouterr().err
    assert err.count("ψ 0.2500 rad") == 2 and err.count("[fe_core]") == 2
    assert err.count("[fingervib] ") == 2
    assert "CellBasis" not in err
    assert enable_progress(quiet=True) is None
    logging.getLogger("fe_core.preload").info("hidden")
    assert "hidden" not in capsys.readouterr().err
