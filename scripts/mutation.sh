#!/usr/bin/env bash
# Mutation testing of the modules that carry the science, each against only its own fast test files.
#
#   scripts/mutation.sh                 # every module below
#   scripts/mutation.sh metrics stats   # some of them
#
# Needs mutmut 3.8 (pip install -e ".[mutation]"). Each module is mutated in a scratch copy of the
# working tree (tracked and untracked, not ignored, files), so the repository is never edited. Prints
# one line per module (mutants, killed, survived, no test, timeout: a "timeout" is rerun without mutmut's
# CPU-time limit and counted as killed or survived by that rerun) and writes every survivor's diff
# to $OUT/<module>.survivors.txt (default OUT=/tmp/depthbench-mutation). reports/tests/mutation.md
# records a run and says, per survivor, why it is equivalent or which test now kills it.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/depthbench-mutation}
JOBS=${JOBS:-2}

# module -> source file | the test files that pin it (fast ones only: each mutant reruns them)
declare -A SOURCE=(
  [metrics]=depthbench/metrics.py
  [stats]=depthbench/report/stats.py
  [tables]=depthbench/report/tables.py
  [evaluation]=depthbench/evaluation.py
  [checkpoint]=depthbench/checkpoint.py
  [nyu]=depthbench/data/nyu.py
)
declare -A TESTS=(
  [metrics]="tests/test_metrics.py tests/test_metrics_edges.py"
  [stats]="tests/test_report_frames.py"
  [tables]="tests/test_report_frames.py"
  [evaluation]="tests/test_protocol_crops.py tests/test_evaluation.py --deselect tests/test_evaluation.py::test_full_resolution_cropped_median_scaled_run"
  [checkpoint]="tests/test_checkpoint_file.py"
  [nyu]="tests/test_nyu.py"
)
ORDER=(metrics stats tables evaluation checkpoint nyu)

python -c "import mutmut" 2>/dev/null || {
  echo "mutmut is not installed: pip install -e '.[mutation]' (mutmut 3.8), then run $0 again." >&2; exit 2; }

mkdir -p "$OUT"
for module in "${@:-${ORDER[@]}}"; do
  [[ -n "${SOURCE[$module]:-}" ]] || { echo "unknown module '$module': choose from ${ORDER[*]}" >&2; exit 2; }
  scratch="$OUT/$module"
  rm -rf "$scratch" && mkdir -p "$scratch"
  git ls-files -z --cached --others --exclude-standard | xargs -0 cp --parents -t "$scratch"
  tests=$(printf '"%s", ' ${TESTS[$module]})
  cat >> "$scratch/pyproject.toml" <<TOML

[tool.mutmut]
source_paths = ["${SOURCE[$module]}"]
pytest_add_cli_args_test_selection = [${tests%, }]
pytest_add_cli_args = ["-q", "-p", "no:cacheprovider"]
also_copy = ["sweeps", "hydra_plugins", "tests", "depthbench"]  # depthbench holds conf/; sweeps/ and the search-path plugin: the studies
TOML
  start=$(date +%s)
  (cd "$scratch" && TQDM_DISABLE=1 MLFLOW_DISABLE_TELEMETRY=true python -m mutmut run --max-children "$JOBS" \
     > mutmut.log 2>&1) || { echo "$module: mutmut failed, see $scratch/mutmut.log" >&2; tail -5 "$scratch/mutmut.log" >&2; continue; }
  (cd "$scratch" && python -m mutmut results --all true 2>/dev/null) > "$OUT/$module.results.txt" || true
  # mutmut's CPU-time limit misfires on a busy machine: rerun each "timeout" mutant's tests without one
  for name in $(grep -E ": timeout$" "$OUT/$module.results.txt" | sed 's/^ *//; s/:.*//'); do
    if (cd "$scratch/mutants" && MUTANT_UNDER_TEST="$name" PYTHONPATH=".:${PYTHONPATH:-}" TQDM_DISABLE=1 \
          MLFLOW_DISABLE_TELEMETRY=true timeout 600 python -m pytest ${TESTS[$module]} -q -x -p no:cacheprovider \
          > /dev/null 2>&1); then verdict=survived; else verdict=killed; fi
    sed -i "s/^\( *\)$name: timeout\$/\1$name: $verdict/" "$OUT/$module.results.txt"
  done
  count() { grep -c ": $1\$" "$OUT/$module.results.txt" || true; }
  total=$(grep -c ": " "$OUT/$module.results.txt" || true)
  echo "$module (${SOURCE[$module]}; ${TESTS[$module]}): $total mutants, $(count killed) killed, $(count survived) survived," \
       "$(count 'no tests') no test, $(count timeout) timeout, $(count suspicious) suspicious — $(( $(date +%s) - start )) s"
  : > "$OUT/$module.survivors.txt"
  for name in $(grep -E ": (survived|no tests)$" "$OUT/$module.results.txt" | sed 's/^ *//; s/:.*//'); do
    { echo "## $name"; (cd "$scratch" && python -m mutmut show "$name" 2>/dev/null) | grep '^[-+][^-+]'; } \
      >> "$OUT/$module.survivors.txt"
  done
done
