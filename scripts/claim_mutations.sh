#!/usr/bin/env bash
# The hand-written mutations of issue 17: each reverses a behaviour the README promises. Each is applied
# to a scratch copy of the working tree and the default (non-slow) tests that pin it are run there; a
# mutation must make them fail ("killed"). Exit status 1 if any survives.
#
#   scripts/claim_mutations.sh            # all of them
#   scripts/claim_mutations.sh pairing    # one
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/depthbench-claims}

# name | file | exact text | replacement | test files
MUTATIONS=(
  "nan-read|depthbench/report/query.py|logged_value(v, bool(nan))|v|tests/test_report_values.py"
  "pairing|depthbench/report/stats.py|(paired[\"b\"] - paired[\"a\"]).to_numpy()|paired[\"b\"].to_numpy() - paired[\"a\"].to_numpy()[::-1]|tests/test_report_values.py tests/test_report_frames.py"
  "checkpoint-guard|depthbench/engine.py|if not all(bool(torch.isfinite(p).all()) for p in model.parameters()):|if False:|tests/test_claims.py"
  "full-resolution-x3|depthbench/evaluation.py|pred_m = pred_n * self.scale.view(-1, 1, 1, 1)|pred_m = pred_n * self.scale.view(-1, 1, 1, 1) * (3 if p.full else 1)|tests/test_evaluation.py"
  "raw-filled-swap|depthbench/data/nyu.py|\"raw\": frames[\"raw\"][k], \"filled\": frames[\"filled\"][k]|\"raw\": frames[\"filled\"][k], \"filled\": frames[\"raw\"][k]|tests/test_nyu.py"
  "resume-batch-size|depthbench/engine.py|range(state.batch * phase.batch_size, len(train_x), phase.batch_size)|range(state.batch * 2, len(train_x), phase.batch_size)|tests/test_claims.py"
  "threshold-nan|depthbench/report/tables.py|np.isfinite(curve[\"value\"]) & (curve[\"value\"] <= curve[\"threshold\"])|curve[\"value\"].fillna(0) <= curve[\"threshold\"]|tests/test_report_values.py tests/test_report_frames.py"
)

status=0
for spec in "${MUTATIONS[@]}"; do
  IFS='|' read -r name file old new tests <<< "$spec"
  [[ $# -gt 0 && ! " $* " =~ " $name " ]] && continue
  scratch="$OUT/$name"
  rm -rf "$scratch" && mkdir -p "$scratch"
  git ls-files -z --cached --others --exclude-standard | xargs -0 cp --parents -t "$scratch"
  OLD="$old" NEW="$new" python - "$scratch/$file" <<'PY' || { echo "$name: the text to mutate is not in $file (update this script)"; status=1; continue; }
import os, sys
path, old, new = sys.argv[1], os.environ["OLD"], os.environ["NEW"]
text = open(path).read()
if text.count(old) != 1:
    sys.exit(1)
open(path, "w").write(text.replace(old, new))
PY
  if (cd "$scratch" && PYTHONPATH="$scratch" TQDM_DISABLE=1 MLFLOW_DISABLE_TELEMETRY=true \
        python -m pytest $tests -q -x -m "not slow" -p no:cacheprovider > "$OUT/$name.log" 2>&1); then
    echo "$name ($file): SURVIVED — $tests all pass"; status=1
  else
    echo "$name ($file): killed — $(grep -m1 -E '^FAILED' "$OUT/$name.log" | cut -c1-150)"
  fi
done
exit $status
