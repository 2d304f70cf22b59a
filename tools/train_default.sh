#!/usr/bin/env bash
# Train a shipped model the documented way: `make model` (the double pendulum's Tustin-Net assets/models/tn_nominal),
# `make model MECHANISM=acrobot` or `MECHANISM=pendubot` (their identified rigid-body models assets/models/rigid_NAME:
# no Tustin-Net balances them, docs/control.md), `MECHANISM=cart_double_pendulum` (its Tustin-Net).
#
#   tools/train_default.sh                      # collect the nominal dataset (seed 1), train the TN (seed 0), refine it
#   MECHANISM=acrobot tools/train_default.sh    # collect the acrobot's dataset (seed 1), identify its rigid-body model
#   STRUCTURE=blackbox MECHANISM=acrobot ...    # the acrobot's Tustin-Net instead (assets/models/tn_acrobot)
#   STRUCTURE=rigid MECHANISM=cart_double_pendulum ...   # the cart's rigid-body model (assets/models/rigid_cart_double_pendulum)
#   MECHANISM=path/to/arm.xml tools/train_default.sh   # a user's file: its rigid-body model runs/models/rigid_arm
#                                                      # (under-actuated: the acrobot's collect recipe)
#
# Two training steps: the default curriculum (start states fitted over a burn-in) into BASE, then the
# refine preset `--from` it (start states from an RTS smoother with the model being trained) into OUT.
# Environment overrides: MECHANISM, TNCTL (the command), DATA (dataset folder), BASE, OUT (model folders), THREADS,
# COLLECT_EXTRA (more `tnctl collect` options after the recipe's, e.g. "--open-loop 50 --lqr 40": a smaller dataset).
# The collector's defaults are the double pendulum's. The acrobot's region of attraction is small, so its LQR
# episodes start within 0.02 rad and 0.05 rad/s of upright, with 1 N m of torque noise (a sixth of its limit);
# and its open-loop episodes start within 0.3 rad of upright, released after 0.5-2 s: under the LQR's high gain
# the torque follows the state, and a model fitted to closed-loop data alone learns the torque's effect wrong
# (the wrong sign at upright), so random torques near upright show it apart from the feedback.
# The cart double pendulum's collecting LQR is a gentle one (force weight 1e-2 per N^2) under 100 N of force noise,
# so that the noise, not the feedback, dominates the force; its episodes start within 0.05 (rad, m) and 0.1 (rad/s,
# m/s) of the target; its open-loop episodes start within 0.3 rad of upright (the cart held by a PD meanwhile).
# Measured against a stiffer LQR (1e-4, 20 N) and without the near-upright open-loop episodes, this is the mix whose
# net's linearisation at upright comes closest to the plant's (docs/learning.md).
# Prints the wall time of each part; the training's own time is also in OUT/config.json (training.seconds).
set -euo pipefail
cd "$(dirname "$0")/.."
TNCTL=${TNCTL:-.venv/bin/tnctl}
MECHANISM=${MECHANISM:-double_pendulum}
UNDER=(--open-loop-angle 0.3 --release 0.5,2 --lqr-torque-noise 1.0 --lqr-init-angle 0.02 --lqr-init-speed 0.05 --fall-angle 0.5)
case "$MECHANISM" in
  double_pendulum) NAME=nominal; COLLECT=() ;;
  acrobot) NAME=acrobot; COLLECT=("${UNDER[@]}"); DEFAULT_STRUCTURE=rigid ;;
  pendubot) NAME=pendubot; COLLECT=("${UNDER[@]}"); DEFAULT_STRUCTURE=rigid ;;
  cart_double_pendulum) NAME=cart_double_pendulum; COLLECT=(--lqr-r 1e-2 --lqr-torque-noise 100 --lqr-init-angle 0.05 --lqr-init-speed 0.1 --open-loop-angle 0.3) ;;
  *)
    # A user's file: its rigid-body model (the file gives the kinematics), into runs/ (assets/ holds the shipped
    # models); an under-actuated one (fewer motors than joints) collects with the acrobot's recipe.
    NAME=$(basename "$MECHANISM" .xml); DEFAULT_STRUCTURE=rigid; USER_FILE=1
    ACTUATED=$("${PYTHON:-.venv/bin/python}" - "$MECHANISM" <<'PY'
import sys
from tnctl.sim.errors import ConfigError
from tnctl.sim.model import PlantSpec, build
try:
    m = build(PlantSpec(mechanism=sys.argv[1])).mechanism
except ConfigError as err:
    sys.exit(f"train_default: {err}")
print("under" if m.m < m.n else "full")
PY
)
    if [ "$ACTUATED" = under ]; then COLLECT=("${UNDER[@]}"); else COLLECT=(); fi ;;
esac
STRUCTURE=${STRUCTURE:-${DEFAULT_STRUCTURE:-blackbox}}
DATA=${DATA:-runs/data/${NAME}_seed1}
BASE=${BASE:-runs/models/tn_${NAME}_base}
if [ "$STRUCTURE" = rigid ]; then KIND=rigid; else KIND=tn; fi
if [ "${USER_FILE:-0}" = 1 ]; then OUT=${OUT:-runs/models/${KIND}_${NAME}}; else OUT=${OUT:-assets/models/${KIND}_${NAME}}; fi
THREADS=${THREADS:-1}

t0=$(date +%s.%N)
if [ -f "$DATA/meta.json" ] && [ "${RECOLLECT:-0}" != "1" ]; then
  echo "train_default: reusing the dataset in $DATA (RECOLLECT=1 to simulate it again)"
else
  # shellcheck disable=SC2086  # COLLECT_EXTRA is a list of options, split on purpose
  "$TNCTL" collect --mechanism "$MECHANISM" --out "$DATA" --seed 1 "${COLLECT[@]}" ${COLLECT_EXTRA:-} --force
fi
t1=$(date +%s.%N)
if [ "$STRUCTURE" = rigid ]; then
  "$TNCTL" train --data "$DATA" --out "$OUT" --structure rigid --force
  t2=$(date +%s.%N)
  python3 - "$t0" "$t1" "$t2" <<'PY'
import json, sys
t0, t1, t2 = map(float, sys.argv[1:])
print(f"train_default: collect {t1 - t0:.1f} s, identify {t2 - t1:.1f} s, total {t2 - t0:.1f} s wall")
print(json.dumps({"collect_s": round(t1 - t0, 2), "identify_s": round(t2 - t1, 2), "total_s": round(t2 - t0, 2)}))
PY
  exit 0
fi
"$TNCTL" train --data "$DATA" --out "$BASE" --arch tn --preset default --seed 0 --threads "$THREADS" --rrd "runs/train_tn_${NAME}_base.rrd" --force
t2=$(date +%s.%N)
"$TNCTL" train --data "$DATA" --out "$OUT" --arch tn --preset refine --from "$BASE" --seed 0 --threads "$THREADS" --rrd "runs/train_tn_${NAME}.rrd" --force
t3=$(date +%s.%N)
python3 - "$t0" "$t1" "$t2" "$t3" <<'PY'
import json, sys
t0, t1, t2, t3 = map(float, sys.argv[1:])
print(f"train_default: collect {t1 - t0:.1f} s, train {t2 - t1:.1f} s, refine {t3 - t2:.1f} s, total {t3 - t0:.1f} s wall")
print(json.dumps({"collect_s": round(t1 - t0, 2), "train_s": round(t2 - t1, 2), "refine_s": round(t3 - t2, 2), "total_s": round(t3 - t0, 2)}))
PY
