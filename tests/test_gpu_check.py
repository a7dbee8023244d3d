"""``scripts/gpu_check.sh``'s table: each benchmark case with its CPU and CUDA figure side by side and their ratio
(the script itself needs a GPU to be worth running; its CPU half is what a machine without one can check)."""

import json
import subprocess
import sys

from tests.conftest import REPO


def test_the_table_puts_cpu_and_cuda_side_by_side(tmp_path):
    cpu = [{"case": "render obj_000021 256x256", "device": "cpu", "fwd_ms": 5.0, "fwd_bwd_ms": 12.0, "open3d_ms": 3.0},
           {"case": "refine obj 21 default", "device": "cpu", "s_per_frame": 1.5, "cold_s": 2.0,
            "icp_s_per_frame": 0.03, "add_0.02d": 1.0}]
    cuda = [{"case": "render obj_000021 256x256", "device": "cuda:0", "fwd_ms": 1.0, "fwd_bwd_ms": 3.0, "open3d_ms": 3.0},
            {"case": "refine obj 21 default", "device": "cuda", "s_per_frame": 0.5, "cold_s": 4.0,
             "icp_s_per_frame": 0.03, "add_0.02d": 0.5}]
    paths = []
    for name, rows in (("cpu", cpu), ("cuda", cuda), ("missing", None)):
        paths.append(tmp_path / f"{name}.json")
        if rows is not None:
            paths[-1].write_text(json.dumps(rows))
    out = subprocess.run([sys.executable, str(REPO / "benchmarks" / "gpu_table.py"), *map(str, paths)],
                         capture_output=True, text=True, check=True).stdout.splitlines()
    assert out[0].split()[:5] == ["case", "unit", "cpu", "cuda", "cpu/cuda"]
    render = next(line for line in out if line.startswith("render"))
    assert render.split()[-5:] == ["12", "3", "4.0", "open3d", "3"] and "ms fwd+bwd" in render
    refine = next(line for line in out if line.startswith("refine"))
    assert "1.5" in refine and "0.5" in refine and refine.split()[7] == "3.0"
    assert refine.endswith("ADD(-S) < 0.02 d cpu 100%, cuda 50%")
