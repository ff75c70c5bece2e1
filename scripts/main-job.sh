#!/usr/bin/env bash
# The README's main job: set up .venv, train PoseKAN on the embedded real mocap with the
# "quick" preset (sized for <= 10 minutes on 2 CPU cores, set-up included), evaluate the
# best-on-validation checkpoint on the held-out test clips, draw the pictures, and print
# where everything is.
#
# Environment: OUT (output folder, default outputs/main-job), SEED (default 0),
#              PRESET (default quick; PRESET=paper runs the full paper settings, hours on CPU).
# Extra arguments go to `train`, e.g. `bash scripts/main-job.sh --epochs 2`.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
OUT="${OUT:-outputs/main-job}"
SEED="${SEED:-0}"
PRESET="${PRESET:-quick}"
RUN="$OUT/posekan-$PRESET-seed$SEED"
start=$(date +%s)

bash scripts/setup-venv.sh
PY="$ROOT/.venv/bin/python"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"

# A fresh run every time: the folder of a previous main job is replaced.
rm -rf "$RUN"
echo "main-job: training PoseKAN (preset $PRESET, seed $SEED) -> $RUN"
"$PY" -m examples.pose3d train --preset "$PRESET" --seed "$SEED" \
    --out-dir "$OUT" --run-name "$(basename "$RUN")" "$@"

echo "main-job: evaluating the best-on-validation checkpoint on the embedded test clips"
"$PY" -m examples.pose3d evaluate --checkpoint "$RUN" --split test --out "$RUN/eval-test"

echo "main-job: drawing pictures"
"$PY" -m examples.pose3d visualize --checkpoint "$RUN" --out "$RUN/figures"

end=$(date +%s)
echo
echo "main-job: done in $((end - start)) s (set-up included)"
echo "  metrics table : $RUN/eval-test/metrics.md"
echo "  metrics JSON  : $RUN/eval-test/metrics.json"
echo "  training log  : $RUN/log.csv ($RUN/log.json)"
echo "  checkpoints   : $RUN/best.pt (best validation MPJPE), $RUN/last.pt"
echo "  pictures      : $RUN/figures/"
