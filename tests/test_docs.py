"""Every code example in the README and in docs/ is executed."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w+)\n(.*?)^```", re.S | re.M)


def blocks(page: Path, language: str) -> list[str]:
    return [body for lang, body in FENCE.findall(page.read_text()) if lang == language]


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_python_examples_run(page, tmp_path, monkeypatch):
    code = blocks(page, "python")
    if not code:
        pytest.skip("no python examples")
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": "__doc_example__"}
    for i, block in enumerate(code):
        exec(compile(block, f"{page.name}[python block {i + 1}]", "exec"), namespace)  # noqa: S102


def test_getting_started_shell_examples_run(tmp_path):
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    for block in blocks(ROOT / "docs" / "getting-started.md", "sh"):
        for line in block.strip().splitlines():
            result = subprocess.run(["bash", "-c", line], cwd=tmp_path, env=env, capture_output=True, text=True)
            assert result.returncode == 0, (line, result.stderr)
    assert (tmp_path / "results" / "table4" / "xt.png").exists()


def test_readme_setup_commands_are_the_ci_commands():
    setup = blocks(ROOT / "README.md", "sh")[:2]
    ci = (ROOT / ".ci" / "run").read_text()
    for command in setup:
        assert command.strip() in ci
