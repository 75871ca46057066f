#!/usr/bin/env bash
# The accelerator path in one command, on a machine with a CUDA GPU (never in CI):
#   1. the training benchmark on the GPU (harness vs textbook loop vs the GPU's measured peak),
#   2. the README's quick 2x2 sweep on the GPU, timed,
#   3. the resume tests (exact continuation, CUDA RNG in the checkpoint) with trainer.device=auto → cuda.
# Prints one table at the end; every step's full output is kept in $OUT (default ./gpu-check).
# Set up first with: pip install -e ".[test]"   (a CUDA build of torch, no constraints file)
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-gpu-check}
mkdir -p "$OUT"
export TQDM_DISABLE=1 MLFLOW_DISABLE_TELEMETRY=true
python -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'no CUDA GPU visible to torch: nothing to check')" || exit 2
gpu=$(python -c "import torch; print(torch.cuda.get_device_name(0))")

t0=$SECONDS
python -m benchmarks speed --device cuda --bf16-models pure,transfer --bf16-steps 6 --out "$OUT/bench.md" \
  > "$OUT/bench.log" 2>&1; bench_rc=$?
bench_s=$((SECONDS - t0))

t0=$SECONDS
(cd "$OUT" && python -m depthbench -m model=pure,transfer loss=rmse,rmsle schedule=quick trainer.device=cuda \
  report.dir=reports > sweep.log 2>&1); sweep_rc=$?
sweep_s=$((SECONDS - t0))

t0=$SECONDS
python -m pytest tests/test_resume.py -q -p no:cacheprovider > "$OUT/resume.log" 2>&1; resume_rc=$?
resume_s=$((SECONDS - t0))

status() { [ "$1" -eq 0 ] && echo ok || echo "FAILED (exit $1)"; }
printf '\n| check on %s | result | seconds | log |\n|---|---|---:|---|\n' "$gpu"
printf '| benchmark (bench.md) | %s | %d | %s |\n' "$(status $bench_rc)" "$bench_s" "$OUT/bench.log"
printf '| quick 2x2 sweep on cuda | %s | %d | %s |\n' "$(status $sweep_rc)" "$sweep_s" "$OUT/sweep.log"
printf '| resume tests on cuda | %s | %d | %s |\n' "$(status $resume_rc)" "$resume_s" "$OUT/resume.log"
grep -E "^\| (pure|transfer) " "$OUT/bench.md" 2>/dev/null | cut -d'|' -f2-8,13 || true
[ $((bench_rc + sweep_rc + resume_rc)) -eq 0 ]
