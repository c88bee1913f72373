"""The README's opening commands are the ones CI runs."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _commands():
    text = (ROOT / "README.md").read_text()
    return re.findall(r"```(?:sh|bash)\n(.*?)```", text, flags=re.S)


def test_readme_opens_with_demo_and_test_commands():
    blocks = _commands()
    assert len(blocks) >= 2
    assert "tagdock demo" in blocks[0]
    assert "pytest" in blocks[1]


def test_ci_runs_exactly_the_readme_test_command():
    test_line = next(line for line in _commands()[1].splitlines() if "pytest" in line).strip()
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert test_line in [line.strip() for line in ci]
