"""README promises: the CLI reference matches --help, and the Quickstart commands are the ones CI runs."""

import re

from poserefine.cli.reference import BEGIN, END, cli_reference
from tests.conftest import REPO


def test_cli_reference_in_sync_with_help():
    text = (REPO / "README.md").read_text()
    section = text[text.index(BEGIN) + len(BEGIN) : text.index(END)].strip()
    assert section == cli_reference().strip(), "run: python -m poserefine.cli.reference"


def test_ci_runs_the_readme_test_command_verbatim():
    readme = (REPO / "README.md").read_text()
    commands = re.findall(r"```bash\n(.*?)\n```", readme.split("## Quickstart", 1)[1].split("\n## ", 1)[0], re.S)
    assert len(commands) == 2, commands
    ci = (REPO / ".ci" / "run").read_text()
    assert commands[1].strip() in ci.splitlines()
