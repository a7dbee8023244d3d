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


def test_refine_answers_help_and_bad_input_before_torch_loads(tmp_path):
    """``poserefine refine --help``, a bad option value and a missing input file (exit 2, one line) load no torch, no
    OpenCV and no trimesh: the settings the options are built from are torch-free, and the command imports its
    readers and the refiner only once the arguments are sound."""
    code = ("import sys\n"
            "from click.testing import CliRunner\n"
            "from poserefine.cli.main import cli\n"
            "args = sys.argv[1:]\n"
            "out = CliRunner().invoke(cli, args)\n"
            "heavy = sorted(m for m in ('torch', 'cv2', 'trimesh', 'open3d', 'numba') if m in sys.modules)\n"
            "print(out.exit_code, heavy, out.output.strip().splitlines()[-1])\n")
    base = ["refine", "--K", "500,500,320,240", "--model", str(tmp_path / "none.ply"), "--out", str(tmp_path / "o")]
    cases = {
        "help": (["refine", "--help"], "0 [] "),
        "option": ([*base, "--rgb", "x.png", "--init", "x.csv", "--iters", "0"], "2 [] Error: Invalid value for '--iters'"),
        "file": ([*base, "--rgb", str(tmp_path / "nope.png"), "--init", "x.csv"],
                 f"2 [] error: {tmp_path / 'nope.png'}: RGB image not found"),
        "device": ([*base, "--rgb", "x.png", "--init", "x.csv", "--device", "mps"], "2 [] Error: Invalid value for '--device'"),
    }
    for name, (args, expected) in cases.items():
        out = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, check=True).stdout
        assert out.startswith(expected), (name, out)
