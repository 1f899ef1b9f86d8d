"""Command-line values that used to be accepted but wrong are refused with one line, exit 2."""

import pytest

from gateway.cli import main


@pytest.mark.parametrize("steps", ["-5", "0"])
def test_simulate_refuses_a_step_limit_below_one(steps, capsys):
    assert main(["simulate", "--grid", "2x2", "--scenario", "none", "--max-steps", steps]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--max-steps" in err[0], err


def test_resume_in_rows_mode_is_refused_before_anything_is_opened(tmp_path, capsys):
    (tmp_path / "field.geojson").write_text("{}")
    cfg = tmp_path / "m.toml"
    cfg.write_text('[mission]\nfield = "field.geojson"\ncoverage = "rows"\n'
                   '[record]\ndir = "runs"\n')
    assert main(["run", "--config", str(cfg), "--resume", str(tmp_path / "old.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "coverage" in err[0] and "--resume" in err[0], err
    assert not (tmp_path / "runs").exists()
