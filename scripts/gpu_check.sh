#!/usr/bin/env bash
# The CUDA path measured, in about 5 minutes, on a machine with a CUDA GPU: the CUDA tests, then benchmarks/render.py
# and benchmarks/refine.py on the CPU and on cuda, printed as one table (benchmarks/gpu_table.py).
#
#   scripts/gpu_check.sh [OUT_DIR]        (default out/gpu_check; logs and JSON rows land there)
#
# It uses ./.venv when there is one, else the machine's python3 (PYTHON overrides). A machine whose python has torch
# but not the project's other dependencies gets them from wheels in ./.whl (installed into a temporary folder, no
# network needed); prepare them on a machine with pip:
#   python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
#       --platform manylinux_2_28_x86_64 --platform manylinux2014_x86_64 -d .whl trimesh kornia kornia_rs open3d-cpu
# Each step has its own time limit, so one that hangs does not take the rest with it. Without CUDA it still runs the
# CPU half (and says so), which is how it is tested.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT_DIR=${1:-out/gpu_check}
mkdir -p "$OUT_DIR"
if [ -n "${PYTHON:-}" ]; then PY=$PYTHON; elif [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
if [ -d .whl ] && ls .whl/*.whl >/dev/null 2>&1; then
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/gpu_check_site \
        .whl/*.whl && export PYTHONPATH=/tmp/gpu_check_site${PYTHONPATH:+:$PYTHONPATH}
fi
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
start=$(date +%s)
step() {  # step NAME LIMIT_S COMMAND...: run, log to OUT_DIR/NAME.log, say how it ended
    local name=$1 limit=$2; shift 2
    local t0=$(date +%s)
    timeout "$limit" "$@" >"$OUT_DIR/$name.log" 2>&1
    local rc=$?
    echo "== $name: exit $rc in $(( $(date +%s) - t0 )) s (log $OUT_DIR/$name.log)"
    tail -n 3 "$OUT_DIR/$name.log" | sed 's/^/   /'
}
nvidia-smi -L 2>/dev/null || echo "nvidia-smi: not found"
"$PY" -c "import torch, sys; print('python', sys.version.split()[0], '| torch', torch.__version__, '| cuda available:', torch.cuda.is_available(), '|', torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'no GPU')"
CUDA=$("$PY" -c "import torch; print(int(torch.cuda.is_available()))" 2>/dev/null || echo 0)
[ "$CUDA" = 1 ] || echo "no CUDA device: the CPU half only"
THREADS=$(( $(nproc) < 4 ? $(nproc) : 4 ))
echo "load average $(cut -d' ' -f1-3 /proc/loadavg), $(nproc) CPUs, $THREADS torch threads"

step cuda_tests 120 "$PY" -m pytest -q -p no:cacheprovider tests/render/test_render_cuda.py tests/render/test_render_raster.py
for dev in cpu $([ "$CUDA" = 1 ] && echo cuda); do
    step "render_$dev" 90 "$PY" benchmarks/render.py --runs 5 --device "$dev" --json "$OUT_DIR/render_$dev.json"
    step "refine_$dev" 150 "$PY" benchmarks/refine.py --n 3 --configs default --threads "$THREADS" --device "$dev" \
        --json "$OUT_DIR/refine_$dev.json"
done
echo
"$PY" benchmarks/gpu_table.py "$OUT_DIR"/render_*.json "$OUT_DIR"/refine_*.json | tee "$OUT_DIR/table.txt"
echo "total $(( $(date +%s) - start )) s"
