#!/usr/bin/env bash
# Behaviour unchanged by a refactor: run every method on the sample capture and
# ../shared/data/beer with the OLD revision, then with the NEW one on the same workdirs
# (so every stage whose key did not change comes from the cache), clear the evaluate
# artifacts and evaluate again with NEW (its renderers re-render the same proxies).
# Usage: benchmarks/refactor_check.sh OLD_REV NEW_REV WORK_DIR
# Writes WORK_DIR/{old,new}_<capture>_<method>_{run,metrics}.json and, comparing them,
# WORK_DIR/refactor_check.json (each method's figures before and after, the stage keys
# that stayed and those that changed).
set -euo pipefail
OLD=$1 NEW=$2 WORK=$(realpath -m "$3")
ROOT=$(cd "$(dirname "$0")/.." && pwd)
PY=$ROOT/.venv/bin/python
mkdir -p "$WORK"
git -C "$ROOT" worktree add -f "$WORK/old" "$OLD" >/dev/null
git -C "$ROOT" worktree add -f "$WORK/new" "$NEW" >/dev/null
cd "$WORK"
[ -d sample ] || PYTHONPATH=$WORK/old $PY -m pipeline.cli sample sample
run() {  # tag code capture workdir method [args]
  local tag=$1 code=$2 cap=$3 wd=$4 m=$5; shift 5
  PYTHONPATH=$code $PY -m pipeline.cli run "$cap" --workdir "$wd" --method "$m" --eval "$@" > "${tag}_$(basename "$wd")_$m.log" 2>&1
  cp "$wd/out/run.json" "${tag}_$(basename "$wd")_${m}_run.json"
  cp "$wd/out/metrics.json" "${tag}_$(basename "$wd")_${m}_metrics.json"
}
for tag in old new; do
  code=$WORK/$tag
  [ $tag = new ] && for wd in ws wb; do PYTHONPATH=$code $PY -m pipeline.cli clean $wd --stage evaluate; done
  for m in planar mesh ldi; do run $tag "$code" sample ws $m; run $tag "$code" "$ROOT/../shared/data/beer" wb $m; done
  run $tag "$code" sample ws gs --config fast; run $tag "$code" "$ROOT/../shared/data/beer" wb gs --config fast
done
$PY - "$WORK" <<'EOF'
import json, sys
from pathlib import Path
work = Path(sys.argv[1])
rows = []
for cap in ("ws", "wb"):
    for m in ("planar", "mesh", "ldi", "gs"):
        get = lambda tag, kind: json.loads((work / f"{tag}_{cap}_{m}_{kind}.json").read_text())
        keys = [{s["stage"]: s["key"] for s in get(tag, "run")["stages"]} for tag in ("old", "new")]
        rows.append({"capture": {"ws": "sample", "wb": "beer"}[cap], "method": m,
                     "before": {k: get("old", "metrics").get(k) for k in ("heldout", "novel")},
                     "after": {k: get("new", "metrics").get(k) for k in ("heldout", "novel")},
                     "same_keys": [s for s in keys[1] if keys[0].get(s) == keys[1][s]],
                     "changed_keys": [s for s in keys[1] if keys[0].get(s) != keys[1][s]]})
(work / "refactor_check.json").write_text(json.dumps({"rows": rows}, indent=1))
print(work / "refactor_check.json")
EOF
