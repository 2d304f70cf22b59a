#!/usr/bin/env bash
# Train the shipped Tustin-Net (assets/models/tn_nominal) the documented way: `make model`.
#
#   tools/train_default.sh            # collect the nominal dataset (seed 1), train the TN (seed 0), refine it
#
# Two training steps: the default curriculum (start states fitted over a burn-in) into BASE, then the
# refine preset `--from` it (start states from an RTS smoother with the model being trained) into OUT.
# Environment overrides: TNCTL (the command), DATA (dataset folder), BASE, OUT (model folders), THREADS.
# Prints the wall time of each part; the training's own time is also in OUT/config.json (training.seconds).
set -euo pipefail
cd "$(dirname "$0")/.."
TNCTL=${TNCTL:-.venv/bin/tnctl}
DATA=${DATA:-runs/data/nominal_seed1}
BASE=${BASE:-runs/models/tn_nominal_base}
OUT=${OUT:-assets/models/tn_nominal}
THREADS=${THREADS:-1}

t0=$(date +%s.%N)
if [ -f "$DATA/meta.json" ] && [ "${RECOLLECT:-0}" != "1" ]; then
  echo "train_default: reusing the dataset in $DATA (RECOLLECT=1 to simulate it again)"
else
  "$TNCTL" collect --out "$DATA" --seed 1 --force
fi
t1=$(date +%s.%N)
"$TNCTL" train --data "$DATA" --out "$BASE" --arch tn --preset default --seed 0 --threads "$THREADS" --rrd runs/train_tn_nominal_base.rrd --force
t2=$(date +%s.%N)
"$TNCTL" train --data "$DATA" --out "$OUT" --arch tn --preset refine --from "$BASE" --seed 0 --threads "$THREADS" --rrd runs/train_tn_nominal.rrd --force
t3=$(date +%s.%N)
python3 - "$t0" "$t1" "$t2" "$t3" <<'PY'
import json, sys
t0, t1, t2, t3 = map(float, sys.argv[1:])
print(f"train_default: collect {t1 - t0:.1f} s, train {t2 - t1:.1f} s, refine {t3 - t2:.1f} s, total {t3 - t0:.1f} s wall")
print(json.dumps({"collect_s": round(t1 - t0, 2), "train_s": round(t2 - t1, 2), "refine_s": round(t3 - t2, 2), "total_s": round(t3 - t0, 2)}))
PY
