"""The README is a front door: short, its two commands true, and its quick start runs as written.

The quick start's ``sh`` blocks are run line by line in a fresh folder that
holds only the repository files they name (a real scan from ``data/real/``),
with the venv's ``ctflow`` first on ``PATH``; each command must succeed and
the files it promises must be there.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).parents[2]
README = REPO / "README.md"
MAX_BYTES = 12 * 1024


def section(text: str, title: str) -> str:
    """The body of the ``## title`` section of a markdown text."""
    m = re.search(rf"^## {re.escape(title)}\s*$(.*?)(?=^## |\Z)", text, flags=re.M | re.S)
    assert m, f"README.md has no '## {title}' section"
    return m.group(1)


def sh_commands(body: str) -> list[str]:
    """The command lines of the ```sh blocks of a markdown text (comments and blank lines left out)."""
    commands = []
    for block in re.findall(r"^```sh\n(.*?)^```", body, flags=re.M | re.S):
        for line in block.splitlines():
            line = line.split(" #")[0].strip()
            if line and not line.startswith("#"):
                commands.append(line)
    return commands


def test_readme_is_a_front_door():
    size = len(README.read_bytes())
    assert size <= MAX_BYTES, f"README.md is {size} bytes; the front door holds at most {MAX_BYTES}"
    text = README.read_text()
    assert "docs/pipeline.png" in text and (REPO / "docs" / "pipeline.png").is_file()


def test_the_two_commands_are_make_targets_that_do_what_the_readme_says():
    makefile = (REPO / "Makefile").read_text()
    commands = sh_commands(section(README.read_text(), "Two commands"))
    assert commands == ["make demo", "make test"]
    demo = re.search(r"^demo:.*\n((?:\t.*\n)+)", makefile, flags=re.M)
    assert demo and "workflows/hand.toml" in demo.group(1)  # "runs workflows/hand.toml end to end"
    assert re.search(r"^test:.*\n\t.*pytest", makefile, flags=re.M)
    assert re.search(r"^docs:", makefile, flags=re.M)  # the README names `make docs` too


def test_quick_start_runs_as_written(tmp_path):
    commands = sh_commands(section(README.read_text(), "Quick start on a real scan"))
    assert commands and commands[0].startswith("ctflow init --from data/real/"), commands
    # the folder holds only the repository files that the commands name
    for cmd in commands:
        for word in shlex.split(cmd):
            if (REPO / word).is_file():
                (tmp_path / word).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy(REPO / word, tmp_path / word)
    env = {**os.environ, "PATH": os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")]),
           "CTFLOW_WORKERS": "2"}
    env.pop("CTFLOW_SCHEDULER", None)
    for cmd in commands:
        r = subprocess.run(["bash", "-c", cmd], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
        assert r.returncode == 0, f"README quick start: `{cmd}` failed ({r.returncode}):\n{r.stdout}\n{r.stderr}"
    assert shutil.which("ctflow", path=env["PATH"]) == str(Path(sys.executable).parent / "ctflow")
    # what the commands promise: the workflow written, the volume exported with its geometry
    written = list((tmp_path / "my-scan").glob("*.toml"))
    assert [p.name for p in written] == ["i13_24737_dxchange.toml"]
    import SimpleITK as sitk

    image = sitk.ReadImage(str(tmp_path / "my-scan" / "recon.nrrd"))
    assert image.GetSize()[0] == image.GetSize()[1] == 160  # the detector's whole width, 160 columns
    assert image.GetSize()[2] == 16  # its 16 rows
