"""Run a measuring command and keep its output as evidence: a log whose first lines say what ran, where and when.

Usage (from the repository root, with the project's venv on PATH or named):

    .venv/bin/python scripts/record.py docs/evidence/readme/demo.log -- .venv/bin/poserefine demo --out /tmp/demo

The log gets a header (``# command:``; ``# commit:`` and the tracked files with uncommitted changes, if any;
``# date:``; ``# load:`` the load averages, the CPU count and model; ``# threads:`` the OpenMP setting), then the
command's stdout and stderr as they came, then a footer with the exit code, the wall time and the load at the end.
The log is written under a temporary name and moved into place only when the command succeeded, so a failed or
interrupted rerun leaves the earlier evidence untouched. Exit code: the command's.

Every figure README.md quotes comes from such a log (``tests/test_readme.py`` checks it); ``scripts/readme_evidence.sh``
reruns all of them back to back.
"""

from __future__ import annotations

import datetime
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def git(*args: str) -> str:
    """Git's output, trailing newline removed (leading blanks kept: porcelain status lines start with one)."""
    return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True).stdout.rstrip("\n")


def cpu_model() -> str:
    """The processor's name as Linux reports it (machines "of one kind" differ: a speed is only comparable on one)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "processor unknown"


def header(command: list[str]) -> list[str]:
    """The provenance lines of a log: what ran, at which commit, when, on how busy a machine."""
    changed = [line[3:] for line in git("status", "--porcelain", "--untracked-files=no").splitlines()]
    dirty = f" with uncommitted changes to {', '.join(changed)}" if changed else ""
    load = os.getloadavg()
    return [f"# command: {shlex.join(command)}",
            f"# commit: {git('rev-parse', '--short=12', 'HEAD')}{dirty}",
            f"# date: {datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
            f"# load: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} ({os.cpu_count()} CPUs, {cpu_model()})",
            f"# threads: OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}"]


def main(argv: list[str]) -> int:
    if len(argv) < 3 or argv[1] != "--":
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        return 2
    log, command = Path(argv[0]), argv[2:]
    log.parent.mkdir(parents=True, exist_ok=True)
    tmp = log.with_name(f".{log.name}.partial")
    start = time.perf_counter()
    with tmp.open("w") as out:
        out.write("\n".join(header(command)) + "\n")
        out.flush()
        # bytes, split at newlines only: text mode would also split at the carriage returns of a progress bar
        proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        for raw in proc.stdout:  # tee: progress stays visible while the log fills
            line = raw.decode("utf-8", errors="replace")
            sys.stdout.write(line)
            sys.stdout.flush()
            out.write(line.rsplit("\r", 1)[-1])  # a progress bar's redraws: only what was left on the line
        code = proc.wait()
        load = os.getloadavg()[0]
        out.write(f"# exit: {code}, wall {time.perf_counter() - start:.1f} s, load at the end {load:.2f}\n")
    if code == 0:
        tmp.replace(log)
    else:
        print(f"record: {command[0]} exited {code}; {log} left as it was, output in {tmp}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
