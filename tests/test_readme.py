"""README.md as a user meets it: its quick commands run from a fresh copy, and its figures link to their sources.

The quick commands are the fenced block that follows the ``<!-- quick-commands -->`` marker.  Each line of that
block is one shell command, run as written from the copy's root; a comment line ``# ... writes PATH`` names the
file the next command must produce.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
MARKER = "<!-- quick-commands -->"
MAX_LINES = 200
WRITES = re.compile(r"\bwrites (\S+)")
LINK = re.compile(r"\]\(([^)\s]+)\)")


def quick_commands(text: str) -> list[tuple[str, str | None]]:
    """(command, expected output file or None) for each command of the marked block, in order."""
    if MARKER not in text:
        raise ValueError(f"README.md has no {MARKER} line before its quick-command block")
    lines = text.split(MARKER, 1)[1].lstrip("\n").splitlines()
    if not lines or not lines[0].startswith("```"):
        raise ValueError(f"the line after {MARKER} in README.md must open a fenced block")
    commands: list[tuple[str, str | None]] = []
    expected: str | None = None
    for line in lines[1:]:
        line = line.strip()
        if line.startswith("```"):
            return commands
        if line.startswith("#"):
            match = WRITES.search(line)
            expected = match.group(1) if match else expected
        elif line:
            commands.append((line, expected))
            expected = None
    raise ValueError(f"the fenced block after {MARKER} in README.md is never closed")


def github_anchor(heading: str) -> str:
    """The anchor GitHub gives a Markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(markdown: Path) -> set[str]:
    return {github_anchor(line.lstrip("#")) for line in markdown.read_text().splitlines() if line.startswith("#")}


def fresh_copy(dest: Path) -> Path:
    """The files a fresh clone of this working tree holds (tracked and new, ignored ones left out)."""
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                            check=True, capture_output=True).stdout.decode().split("\0")
    for name in filter(None, listed):
        src = REPO / name
        if src.is_file():  # a tracked file deleted in the working tree is not in the copy either
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    return dest


def test_readme_is_short_and_its_figures_link_to_committed_sources():
    text = README.read_text()
    assert len(text.splitlines()) <= MAX_LINES, f"README.md has {len(text.splitlines())} lines; at most {MAX_LINES}"
    links = LINK.findall(text)
    sources = [link for link in links if link.startswith(("benchmarks/results/", "docs/experiments.md"))]
    assert any(s.startswith("benchmarks/results/") for s in sources), "no figure links to benchmarks/results/"
    assert any(s.startswith("docs/experiments.md#") for s in sources), "no figure links to a docs/experiments.md entry"
    for link in links:
        assert not link.startswith(("results/", "./results/")), f"README.md links to the untracked {link}"
    for link in sources:
        path, _, anchor = link.partition("#")
        assert (REPO / path).is_file(), f"README.md links to {path}, which does not exist"
        if anchor:
            assert anchor in anchors(REPO / path), f"README.md links to #{anchor}, no heading of {path} has it"


def test_quick_command_parser_reads_commands_and_their_outputs():
    text = f"intro\n{MARKER}\n```bash\n# step one writes a/b.ckpt\nrun one\n\nrun two  \n```\nafter\n"
    assert quick_commands(text) == [("run one", "a/b.ckpt"), ("run two", None)]
    with pytest.raises(ValueError, match="never closed"):
        quick_commands(f"{MARKER}\n```bash\nrun one\n")


@pytest.mark.integration
def test_readme_quick_commands_run_in_order_from_a_fresh_copy(tmp_path):
    commands = quick_commands(README.read_text())
    assert commands, "the quick-command block of README.md is empty"
    root = fresh_copy(tmp_path / "clone")
    env = {**os.environ, "PYTHONPATH": str(root), "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1",
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}  # the venv, activated
    for command, expected in commands:
        done = subprocess.run(command, shell=True, executable="/bin/bash", cwd=root, env=env, capture_output=True,
                              text=True, timeout=600)
        assert done.returncode == 0, f"`{command}` exited {done.returncode}:\n{(done.stdout + done.stderr)[-3000:]}"
        if expected is not None:
            assert (root / expected).is_file(), f"`{command}` did not write {expected}"
            if expected.endswith(".ckpt"):
                import torch

                checkpoint = torch.load(root / expected, map_location="cpu", weights_only=False)
                assert checkpoint["global_step"] > 0 and checkpoint["state_dict"], f"{expected} holds no training"
