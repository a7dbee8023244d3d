"""The command line starts the same way as the console script and as ``python -m`` (which torchrun uses)."""

import os
import subprocess
import sys


def test_python_m_runs_the_command_group_and_sets_the_thread_policy():
    out = subprocess.run([sys.executable, "-m", "poserefine.cli.main", "--help"], capture_output=True, text=True,
                         check=True).stdout
    assert "Refine 6D object poses" in out and "refine" in out
    code = "import os, poserefine.cli.main, torch; print(os.environ['OMP_WAIT_POLICY'])"
    env_default = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                                 env={k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"})
    assert env_default.stdout.strip() == "PASSIVE"
    kept = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                          env={**os.environ, "OMP_WAIT_POLICY": "ACTIVE"})
    assert kept.stdout.strip() == "ACTIVE"  # the user's own setting wins


def test_the_group_loads_no_command_until_one_runs():
    """``poserefine --help`` and importing the CLI load neither torch nor any command: only the command that runs
    imports its module (and with it the library)."""
    code = ("import sys\n"
            "from click.testing import CliRunner\n"
            "from poserefine.cli.main import cli\n"
            "out = CliRunner().invoke(cli, ['--help'])\n"
            "assert out.exit_code == 0 and 'refine' in out.output, out.output\n"
            "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith(('poserefine.cli.', 'cli.'))))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "['poserefine.cli.main']", out


def test_the_command_list_matches_the_commands():
    """:data:`COMMANDS` names every command once, and :data:`SUMMARIES` holds the first paragraph of each one's own
    help, so the group's --help lists what each command says of itself."""
    import importlib

    import click

    from poserefine.cli.main import COMMANDS, SUMMARIES, cli

    assert set(COMMANDS) == set(SUMMARIES)
    ctx = click.Context(cli)
    for name in COMMANDS:
        cmd = cli.get_command(ctx, name)
        assert cmd.name == name, (name, cmd.name)
        assert SUMMARIES[name] == " ".join(cmd.help.split("\n\n")[0].split()), name
    modules = {importlib.import_module(f"poserefine.cli.{module}") for module, _ in COMMANDS.values()}
    defined = {obj.name for m in modules for obj in vars(m).values() if isinstance(obj, click.Command)
               and obj.callback.__module__ == m.__name__}
    assert defined == set(COMMANDS)  # no command module defines a command the group does not list
