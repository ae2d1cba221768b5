"""The README's results section is the output of benchmarks/readme_results.py on the committed results."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_readme_results_section_is_up_to_date():
    completed = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "readme_results.py"), "--check"], capture_output=True, text=True
    )
    assert completed.returncode == 0, "README.md is out of date: run python benchmarks/readme_results.py"


def test_readme_shows_the_two_commands_first():
    text = (ROOT / "README.md").read_text()
    first_block = text.split("```", 2)[1]
    assert "make demo" in first_block and "make test" in first_block
