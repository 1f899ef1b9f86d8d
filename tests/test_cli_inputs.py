"""Command-line values that used to be accepted but wrong are refused with one line, exit 2."""

import pytest

from gateway.cli import main


@pytest.mark.parametrize("steps", ["-5", "0"])
def test_simulate_refuses_a_step_limit_below_one(steps, capsys):
    assert main(["simulate", "--grid", "2x2", "--scenario", "none", "--max-steps", steps]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--max-steps" in err[0], err
