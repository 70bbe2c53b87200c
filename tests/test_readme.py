"""The README's Python example runs as it stands and does what it says."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_example() -> str:
    section = README.read_text().split("## Python API", 1)[1]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, "README: no python block under 'Python API'"
    return match.group(1)


@pytest.mark.slow
def test_readme_python_example_runs(tmp_path: Path):
    root = str(README.parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(
        [sys.executable, "-c", _python_example()], cwd=tmp_path, env=env,
        capture_output=True, text=True, timeout=1200,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert re.search(r"reference gait, HR_knee locked: x = -?\d+\.\d\d m after 2 s", proc.stdout)
    runs = [p for p in (tmp_path / "runs").iterdir() if p.name.startswith("ref_metarl-s0-")]
    assert len(runs) == 1 and (runs[0] / "checkpoints").is_dir()
    table = (tmp_path / "runs" / "eval" / "table.md").read_text()
    assert "| x-distance (m) ↑ | ref_metarl |" in table and "FL_knee | HR_hip |" in table
    assert table in proc.stdout
