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
