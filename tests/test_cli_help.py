"""`--help` shows help text as written: square brackets survive (no Rich markup eats them), and example
blocks keep one command a line."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from taxpose_cli.cli import app


def _help(*args: str) -> str:
    result = CliRunner().invoke(app, [*args, "--help"], terminal_width=200)
    assert result.exit_code == 0, result.output
    return result.output


@pytest.mark.parametrize(
    "args, text",
    [
        (("eval", "ndf"), "[data/models/ndf_<object>_grasp.pt]"),
        (("eval", "ndf"), "[data/models/ndf_<object>_place.pt]"),
        (("predict",), "[the shipped data/models/<task>.pt of --task]"),
        (("data", "generate", "ndf"), "[data/ndf/<object>_<phase>"),
    ],
)
def test_bracketed_help_survives(args, text):
    assert text in " ".join(_help(*args).split())


def test_examples_stay_one_a_line():
    lines = [line.strip() for line in _help("plan").splitlines()]
    assert "taxpose plan mug.ply rack.ply --pose pose.json -o path.json" in lines
