"""The README's Python examples run as printed: every ```python block of README.md, verbatim,
each in a fresh interpreter (nothing imported or registered before it), in a folder whose
`runs/reach` holds a real FetchReach policy (support's hand-built expert, in the learner's
checkpoint layout, as `d2sr train` leaves it)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from support.data import fake_run
from support.processes import REPO

PYTHON_BLOCK = re.compile(r"^```python\n(.*?)^```$", re.MULTILINE | re.DOTALL)


def test_every_python_block_of_the_readme_runs_as_printed(tmp_path: Path) -> None:
    blocks = PYTHON_BLOCK.findall((REPO / "README.md").read_text())
    assert blocks, "README.md has no ```python block"
    fake_run(tmp_path / "runs" / "reach")
    for number, block in enumerate(blocks, 1):
        result = subprocess.run(
            [sys.executable, "-c", block], cwd=tmp_path, capture_output=True, text=True, timeout=300
        )
        assert result.returncode == 0, f"README.md's python block {number}:\n{block}\n{result.stderr[-3000:]}"
