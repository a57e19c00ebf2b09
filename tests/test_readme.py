"""README's two commands exist, and CI runs exactly README's test command."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _bash_blocks(text: str) -> list[str]:
    return [b.strip() for b in re.findall(r"```bash\n(.*?)```", text, flags=re.S)]


def test_readme_commands_and_ci_agree():
    readme = (ROOT / "README.md").read_text()
    blocks = _bash_blocks(readme)
    assert blocks[0] == "python -m pip install -e . && jaxreorient demo"
    test_cmd = blocks[1]
    assert "pytest" in test_cmd
    ci_lines = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert test_cmd in ci_lines, "CI must run exactly README's test command"
    # Both commands appear before the usage section.
    assert readme.index(test_cmd) < readme.index("## Usage")
