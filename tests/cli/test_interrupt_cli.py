"""Ctrl-C during a real run: exit 130, and the earlier result in --out untouched."""

import signal
import subprocess
import sys
import time

from tests.conftest import REPO


def test_ctrl_c_during_the_demo_exits_130_and_keeps_the_earlier_result(tmp_path):
    out = tmp_path / "demo"
    out.mkdir()
    marker = out / "refined.json"
    marker.write_text('{"earlier": true}\n')
    stderr_path = tmp_path / "stderr.txt"
    with open(stderr_path, "wb") as stderr:
        proc = subprocess.Popen([sys.executable, "-m", "poserefine.cli.main", "demo", "--out", str(out), "--iters", "200"],
                                cwd=REPO, stdout=subprocess.DEVNULL, stderr=stderr,
                                # SIGINT as in a terminal, also when this test run was started in the background
                                # of a non-interactive shell (which ignores it, and children inherit that)
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        try:
            deadline = time.monotonic() + 120  # generous: only a bound on a hung start, not a timing assert
            while b"refining" not in stderr_path.read_bytes() and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            assert proc.poll() is None, stderr_path.read_text()
            proc.send_signal(signal.SIGINT)
            rc = proc.wait(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    err = stderr_path.read_text()
    assert rc == 130, err
    assert err.rstrip().endswith("interrupted"), err
    assert marker.read_text() == '{"earlier": true}\n'
    assert not (out / "refined.csv").exists()
    assert not [p for p in tmp_path.iterdir() if ".staging-" in p.name]
