#!/usr/bin/env bash
# The GPU check, one short script (<= 8 minutes on one H100; its steps' timeouts add up to 7.5):
# prints nvidia-smi and torch's view of CUDA, runs the suite's GPU-marked tests (pytest -m gpu:
# they run on CUDA when torch sees a GPU) and benchmarks/bench_step.py on CUDA, each under its
# own timeout.
#
#   bash benchmarks/gpu_check.sh            run it (logs under $OUT when set, else /tmp/fwm_gpu_check)
#   bash benchmarks/gpu_check.sh --dry-run  print the commands it would run, run none
#
# Without a GPU (no nvidia-smi, or torch built without CUDA / seeing none) it says so and exits 0
# after the first step, so that it can be tried on any machine. Exit status: 0 when every step
# that ran passed (or was skipped for want of a GPU), 1 otherwise. The embedded model must be in
# the model cache already (FWM_GYM_CACHE, filled by a first `fwm-gym demo`): the device machine
# reaches no network.
set -u -o pipefail

cd "$(dirname "$0")/.."
DRY=0
if [ "${1:-}" = "--dry-run" ]; then DRY=1; elif [ $# -gt 0 ]; then echo "usage: bash benchmarks/gpu_check.sh [--dry-run]" >&2; exit 2; fi
PY="${PYTHON:-}"
if [ -z "$PY" ]; then if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi; fi
LOGS="${OUT:-${TMPDIR:-/tmp}/fwm_gpu_check}"
mkdir -p "$LOGS"
SUMMARY="$LOGS/summary.txt"
: >"$SUMMARY"
FAILED=0

say() { echo "== $*" | tee -a "$SUMMARY"; }

# step NAME TIMEOUT_S CMD...: run CMD under a timeout, its output to the screen and LOGS/NAME.log.
step() {
    local name=$1 limit=$2
    shift 2
    if [ "$DRY" = 1 ]; then
        say "would run ($name, timeout ${limit}s): $*"
        return 0
    fi
    local t0=$SECONDS rc
    timeout "$limit" "$@" 2>&1 | tee "$LOGS/$name.log"
    rc=${PIPESTATUS[0]}
    if [ "$name" = pytest_gpu ] && [ "$rc" = 5 ]; then
        say "$name: no test is marked gpu (exit 5), nothing to run"
        return 0
    fi
    [ "$rc" = 124 ] && say "$name: TIMED OUT after ${limit}s"
    say "$name: exit $rc in $((SECONDS - t0)) s"
    [ "$rc" = 0 ] || FAILED=1
}

say "gpu_check $(date -u +%Y-%m-%dT%H:%M:%SZ) on $(hostname), python $PY, logs in $LOGS"
if command -v nvidia-smi >/dev/null 2>&1; then
    nvidia-smi 2>&1 | tee "$LOGS/nvidia-smi.txt"
else
    say "no nvidia-smi on this machine"
fi
CUDA=$("$PY" -c 'import torch; print(torch.cuda.device_count() if torch.cuda.is_available() else 0, torch.__version__, torch.version.cuda)' 2>&1 | tail -1)
say "torch: CUDA devices, torch version, CUDA build = $CUDA"
GPUS=${CUDA%% *}
[[ "$GPUS" =~ ^[0-9]+$ ]] || GPUS=0 # torch did not import
if [ "$GPUS" = 0 ] && [ "$DRY" = 0 ]; then
    say "SKIP: torch sees no CUDA GPU here; nothing else runs (--dry-run shows the commands)"
    exit 0
fi

# The suite's GPU-marked tests (pyproject's `gpu` marker).
step pytest_gpu 150 "$PY" -m pytest tests -m gpu -q -p no:cacheprovider

# bench_step on CUDA: its --device flag where it has one; else the embedded model's device="auto",
# which is CUDA when torch sees a GPU.
BENCH=(benchmarks/bench_step.py --steps 12 --envs 16 --memory-steps 24)
if "$PY" benchmarks/bench_step.py --help 2>/dev/null | grep -q -- "--device"; then
    BENCH+=(--device cuda)
else
    say "bench_step.py has no --device flag: the model's device='auto' picks CUDA"
fi
step bench_step 300 "$PY" "${BENCH[@]}"

if [ "$DRY" = 1 ]; then
    say "gpu_check: dry run, nothing ran (at most 150 + 300 s of steps on a GPU machine)"
elif [ "$FAILED" = 0 ]; then
    say "gpu_check: every step passed"
else
    say "gpu_check: a step FAILED (see $LOGS)"
fi
exit "$FAILED"
