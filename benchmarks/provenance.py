"""Where a benchmark's figures come from: the commit, the tracked files changed since it, the date and the command
(the lines ``scripts/record.py`` writes at the top of a log)."""

from __future__ import annotations

import shlex
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def git(*cmd: str) -> str:
    """Git's output in the repository ("" where git or the repository is missing)."""
    try:
        return subprocess.run(["git", *cmd], cwd=REPO, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return ""


def commit() -> str:
    return git("rev-parse", "--short", "HEAD").strip() or "unknown"


def changed_files() -> list[str]:
    """Tracked files whose working copy differs from the commit."""
    return [line[3:] for line in git("status", "--porcelain", "--untracked-files=no").splitlines()]


def command_line() -> str:
    return shlex.join([Path(sys.executable).name, *sys.argv])


def now() -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S %z")
