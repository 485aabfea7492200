"""The README's Python examples run as written (from the repository's root)."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BLOCKS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)


def test_readme_has_python_examples():
    assert len(BLOCKS) >= 2


@pytest.mark.parametrize("k", range(len(BLOCKS)))
def test_readme_example_runs(k, tmp_path, monkeypatch, capsys):
    # The examples use paths relative to the root (models/...) and write under results/:
    # run them in a copy of the root's layout that links models/ (results go to tmp_path).
    (tmp_path / "models").symlink_to(ROOT / "models")
    monkeypatch.chdir(tmp_path)
    exec(compile(BLOCKS[k], f"README.md python block {k}", "exec"), {"__name__": "__readme__"})
    out = capsys.readouterr().out.splitlines()
    assert out, "the example printed nothing"
    # every line it prints reports a converged solve: a stage's status or a solver summary
    assert all("Solve_Succeeded" in ln or ": converged (" in ln for ln in out), out
