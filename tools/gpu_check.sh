#!/usr/bin/env bash
# The GPU check: one command on a machine with a CUDA GPU, about 8 minutes on one GPU.
#
#   bash tools/gpu_check.sh                  # needs a visible CUDA device; exits 2 (and checks nothing) without one
#   DEVICE=cpu bash tools/gpu_check.sh       # the same steps on this machine's CPU (checks the script; slow figures)
#
# Steps: the smoke benchmark (built on the CPU); the smoke pipeline (SFT, then GRPO from it) on the device in fp32
# and in bf16, each GRPO run printing its replay check (max |log ratio| before the first update; bf16 matmuls, fp32
# log-probs: dial_trl/precision.py); a 2-process torchrun GRPO run when two GPUs are visible; throughput of the
# default model (tools/bench_device.py: SFT steps/s, GRPO iterations/s and trajectories/s at K = 16 x 4 scenes and
# x 32) on the device in fp32 and bf16, beside the same figures on this machine's CPU. Prints a summary; the
# figures are also written as JSON under $OUT_DIR (default reports/bench/gpu_check). Only what ran is reported.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python
DEVICE=${DEVICE:-cuda}
OUT=${OUT_DIR:-reports/bench/gpu_check}
SECONDS_PER_FIGURE=${SECONDS_PER_FIGURE:-10}
SCENES=${SCENES:-4 32}  # GRPO scene counts of the throughput figures (K = 16 each)

if [ "$DEVICE" = cuda ] && ! "$PY" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  echo "[gpu_check] no CUDA device is visible: nothing checked (DEVICE=cpu runs the same steps on the CPU)"
  exit 2
fi
NGPU=$("$PY" -c "import torch; print(torch.cuda.device_count())")
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
mkdir -p "$OUT"
log() { echo "[gpu_check] $*"; }
step() {  # step LOGFILE COMMAND...: run it, its output into LOGFILE; on failure show the log's tail and stop
  local logf=$1
  shift
  "$@" > "$logf" 2>&1 || { log "FAILED: $*"; tr '\r' '\n' < "$logf" | tail -n 40; exit 1; }
}

log "device $DEVICE ($NGPU CUDA devices visible); scratch $WORK"
log "1/4 smoke benchmark"
step "$WORK/build.log" "$PY" tools/build_dataset.py --preset smoke --out "$WORK/bench"

for prec in fp32 bf16; do
  log "2/4 smoke pipeline, $prec"
  step "$WORK/sft-$prec.log" "$PY" recipes/sft.py --preset smoke --data.dataset "$WORK/bench" \
    --run.device "$DEVICE" --precision "$prec" --run.wandb false --run.dir "$WORK/sft-$prec"
  step "$WORK/grpo-$prec.log" "$PY" recipes/grpo_multi_intent.py --preset smoke \
    --init.sft_checkpoint "$WORK/sft-$prec/checkpoints/last.pt" --run.device "$DEVICE" --precision "$prec" \
    --run.wandb false --run.dir "$WORK/grpo-$prec"
done

if [ "$DEVICE" = cuda ] && [ "$NGPU" -ge 2 ]; then
  log "3/4 GRPO with 2 processes (torchrun, NCCL)"
  step "$WORK/grpo-2gpu.log" "$PY" -m torch.distributed.run --standalone --nproc_per_node 2 \
    recipes/grpo_multi_intent.py --preset smoke --init.sft_checkpoint "$WORK/sft-fp32/checkpoints/last.pt" \
    --run.device cuda --run.wandb false --run.dir "$WORK/grpo-2gpu"
else
  log "3/4 skipped: the 2-process run needs 2 GPUs"
fi

log "4/4 throughput (tools/bench_device.py)"
for prec in fp32 bf16; do
  step "$WORK/bench-$DEVICE-$prec.txt" "$PY" tools/bench_device.py --device "$DEVICE" --precision "$prec" \
    --scenes $SCENES --seconds "$SECONDS_PER_FIGURE" --json "$OUT/$DEVICE-$prec.json"
done
if [ "$DEVICE" != cpu ]; then
  step "$WORK/bench-cpu-fp32.txt" "$PY" tools/bench_device.py --device cpu --precision fp32 --scenes $SCENES \
    --seconds "$SECONDS_PER_FIGURE" --json "$OUT/cpu-fp32.json"
fi

echo
echo "=== gpu_check summary ($DEVICE) ==="
for prec in fp32 bf16; do
  replay=$(tr '\r' '\n' < "$WORK/grpo-$prec.log" | grep -m1 "replay check" || echo "replay check: not printed")
  final=$(grep -m1 "selected (best held-out)" "$WORK/grpo-$prec.log" || echo "no selected checkpoint line")
  echo "smoke pipeline $prec: $replay"
  echo "  $final"
done
[ -f "$WORK/grpo-2gpu.log" ] && echo "2 GPUs: $(tr '\r' '\n' < "$WORK/grpo-2gpu.log" | grep -m1 "replay check")"
for f in "$WORK"/bench-*.txt; do
  cat "$f"
done
echo "JSON: $OUT"
