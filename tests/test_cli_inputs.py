"""Command-line values that used to be accepted but wrong are refused with one line, exit 2."""

import subprocess
import sys

import pytest

from gateway.cli import main


@pytest.mark.parametrize("steps", ["-5", "0"])
def test_simulate_refuses_a_step_limit_below_one(steps, capsys):
    assert main(["simulate", "--grid", "2x2", "--scenario", "none", "--max-steps", steps]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--max-steps" in err[0], err


def test_resume_in_rows_mode_reads_the_recording(tmp_path, capsys):
    """Rows mode resumes (issue #18 item 2; it was refused): a missing recording is the
    one line, before anything is opened."""
    import json

    from planner.field import grid_field

    (tmp_path / "field.geojson").write_text(json.dumps(grid_field(2, 2).to_geojson()))
    cfg = tmp_path / "m.toml"
    cfg.write_text('[mission]\nfield = "field.geojson"\ncoverage = "rows"\n'
                   '[record]\ndir = "runs"\n')
    assert main(["run", "--config", str(cfg), "--resume", str(tmp_path / "old.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "old.mcap" in err[0] and "coverage" not in err[0], err
    assert not (tmp_path / "runs").exists()


def test_the_command_table_matches_what_the_modules_register() -> None:
    """gateway.cli.COMMANDS (which module to import for a command line) names every command
    the modules add, and a command line imports only its own module."""
    import argparse

    from gateway.cli import COMMANDS, MOCKS, build_parser

    def choices(p: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
        sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
        return dict(sub.choices)

    full = choices(build_parser())
    assert set(full) == set(COMMANDS) | {"mock"}
    assert set(choices(full["mock"])) == set(MOCKS)
    for name in COMMANDS:
        assert set(choices(build_parser([name, "--help"]))) == {name, "mock"}
    assert set(choices(choices(build_parser(["mock", "ugv"]))["mock"])) == {"ugv"}
    assert set(choices(build_parser(["nosuch"]))) == set(full)


def test_a_mock_ugv_starts_without_the_planner() -> None:
    code = ("import sys; from gateway.cli import build_parser; build_parser(['mock', 'ugv']); "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'ortools', "
            "'matplotlib', 'rasterio'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]", out


@pytest.mark.parametrize("flag,value", [("--lane-half-width-m", "-0.5"), ("--arrive-m", "0"),
                                        ("--turn-radius-m", "100"), ("--speed-mps", "60")])
def test_ugv_bridge_refuses_a_bad_value_in_one_line_exit_2(flag, value, capsys):
    """``fieldgw ugv-bridge`` checks its numbers before it opens anything."""
    from gateway.cli import main

    assert main(["ugv-bridge", "--ugv", "ugv1", "--field-id", "f", "--mavlink",
                 "udpin:127.0.0.1:0", flag, value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag in err[0], err
