#!/usr/bin/env bash
# Reruns every measurement README.md quotes into docs/evidence/readme/, each through scripts/record.py (so each log
# starts with its command, commit, date and load). tests/test_readme.py checks that each figure the README quotes
# appears in the log its paragraph links to.
#
#   scripts/readme_evidence.sh                 # all, back to back (about 40 min on the project's 2-core CPU)
#   scripts/readme_evidence.sh demo speed      # some: demo fresh accuracy stay rgb harm speed call
#
# Run the timing steps (demo, speed) with nothing else busy on the machine: their logs note the load.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
RECORD=("$PY" scripts/record.py)
E=docs/evidence/readme
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
STEPS=("$@")
[ ${#STEPS[@]} -gt 0 ] || STEPS=(demo fresh accuracy stay rgb harm speed call)

for step in "${STEPS[@]}"; do
    case $step in
    demo)  # the Quickstart's first command as a user runs it (a second run: the compiled loops are cached), timed whole
        .venv/bin/poserefine demo --out "$TMP/demo_first" >/dev/null 2>&1
        "${RECORD[@]}" $E/demo.log -- .venv/bin/poserefine demo --out "$TMP/demo" ;;
    fresh)  # the Quickstart's two steps in a fresh clone: the first demo of a new checkout compiles the loops
        git clone -q . "$TMP/clone"
        (cd "$TMP/clone" && ./scripts/setup.sh >/dev/null \
            && .venv/bin/python scripts/record.py log -- .venv/bin/poserefine demo --out out/demo)
        cp "$TMP/clone/log" $E/demo_fresh_clone.log ;;
    accuracy)  # precision and AR from small starts, the basin from large ones, against ICP from the same starts
        OMP_NUM_THREADS=1 "${RECORD[@]}" $E/accuracy.log -- "$PY" benchmarks/refine_accuracy.py --n 20 \
            --levels small,medium,large --variants default,paper,k1,icp --out $E/accuracy.json ;;
    stay)  # started at the truth: where each objective's minimum lies, and where ICP's does
        OMP_NUM_THREADS=1 "${RECORD[@]}" $E/stay_at_truth.log -- "$PY" benchmarks/stay_at_truth.py \
            --only mask,geom,full --objectives paper,unbiased --icp ;;
    rgb)  # RGB-only: the LineMOD frames have no depth
        for objective in unbiased paper; do
            "${RECORD[@]}" $E/rgb_only_$objective.log -- .venv/bin/poserefine study samples/lm-rgb --n 20 \
                --iters 200 --objective $objective --out "$TMP/rgb_$objective"
        done ;;
    harm)  # do no harm: good starts (real frame, and each object re-rendered at its annotation), a peer's estimates
        OMP_NUM_THREADS=1 "${RECORD[@]}" $E/good_start.log -- "$PY" benchmarks/good_start.py --n 20 --icp --hypotheses 4
        OMP_NUM_THREADS=1 "${RECORD[@]}" $E/good_start_rendered.log -- "$PY" benchmarks/good_start.py --n 20 --icp \
            --hypotheses 4 --frame rendered
        OMP_NUM_THREADS=1 "${RECORD[@]}" $E/peer.log -- "$PY" benchmarks/refine_accuracy.py --n 20 --levels peer \
            --variants default,icp ;;
    speed)  # seconds per frame in one process, refiner and ICP timed alike (a warm-up call, then the mean)
        "${RECORD[@]}" $E/speed.log -- "$PY" benchmarks/refine.py --n 10 --threads 1 --configs default
        "${RECORD[@]}" $E/speed_perceptual.log -- "$PY" benchmarks/refine.py --n 10 --threads 1 --configs default \
            --obj 21 --perceptual
        # a second run: the spread from one run to the next on this machine
        "${RECORD[@]}" $E/speed_run2.log -- "$PY" benchmarks/refine.py --n 10 --threads 1 --configs default ;;
    call)  # a whole poserefine refine call in a new process, as a user makes it, against an ICP script's; the answers
        # that load nothing heavy (--help, exit-2 errors)
        "${RECORD[@]}" $E/cli_call.log -- "$PY" benchmarks/cli_call.py --n 5
        "${RECORD[@]}" $E/startup.log -- "$PY" benchmarks/startup.py --n 5 ;;
    *) echo "unknown step $step (demo fresh accuracy stay rgb harm speed call)" >&2; exit 2 ;;
    esac
done
