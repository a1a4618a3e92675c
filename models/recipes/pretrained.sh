#!/usr/bin/env bash
# Reproduces the shipped model models/pretrained/deepvo-dis-384x128/ end to end, from a checkout with
# its venv (make .venv/.deepvo-installed) and ../shared/data/kitti_gt_poses beside it:
#
#   nice -n 10 models/recipes/pretrained.sh            # 74 min on the 2-core CPU that trained it
#
# 1. Render randomised drives (vo-synth --poses --randomize) along real KITTI trajectories:
#    training 26 stretches of 150 frames of 00, 02, 03, 05, 08, 09; validation 04 (all 271 frames,
#    nearly straight) and the 200 frames of 02 and of 09 that turn most (02 from 2401, 09 from 927:
#    the largest summed |yaw| among windows 30 frames clear of every training stretch); held out
#    for bench/accuracy.py 07 and 10 (500 frames each); and, for stage 3 only, 21 more training
#    stretches midway between the first ones. KITTI 06 (the real test clip's sequence) and 01 are
#    never rendered.
# 2. Train the `pretrained` preset (DIS flow at 384x128, a batch-normalised conv stack, hidden 128,
#    batch 2, half the training chunks mirrored left-right, best.pt the epoch of the lowest mean
#    validation t_rel) on cached flow. The drives' looks are randomised at render time;
#    training-time photometric augmentation (training/augment.py) is off here, since it bypasses
#    the flow cache and these shared 2-core machines could not afford it. Early stopping on the
#    validation loss ends it after epoch 20.
# 3. Refit: a new run keeps that run's best conv encoder, frozen (--init-from, --freeze-encoder), and
#    trains a fresh LSTM and output layers on its features over all 47 training stretches,
#    standardised per feature over the training flows and scaled by 1/sqrt(feature count), so the
#    LSTM's gates start unsaturated (--feature-norm standardize; training/refit.py): a linear
#    read-out of those features predicts the motion far better than the LSTM trained end to end.
#    The statistics pass keeps the frozen encoder's features of every training pair, and epoch 1
#    those of the validation pairs, so an epoch runs only the LSTM: 13-32 s instead of 150-220.
#    best.pt is again the epoch of the lowest validation t_rel.
# 4. Export the refit to ONNX with the parity gate, then store the weights as float16
#    (export/fp16.py), with parity against the checkpoint recorded in the model folder.
# Stages whose output exists are skipped, and training resumes its run folder's last.pt, so an
# interrupted run continues (RETRAIN=1 starts training over). MAX_EPOCHS (default 24, the preset's
# cap) caps stage 2: 2.5-3.7 min an epoch on the machine that trained the shipped model.
# REFIT_EPOCHS (default 20; the shipped refit's epochs 21-30 never beat its epoch 18 on validation)
# caps stage 3: 9 min in all there (3.7 min of flow and feature statistics, then the epochs).
# JOBS (default: the CPU count) drives are rendered at a time.
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/../.." && pwd)
BIN=${BIN:-$ROOT/.venv/bin}
POSES=${POSES:-$ROOT/../shared/data/kitti_gt_poses}
WORK=${WORK:-$ROOT/build/pretrained}
NAME=deepvo-dis-384x128
OUT=${OUT:-$ROOT/models/pretrained/$NAME}
SEED=15
FRAMES=150
DATA=$WORK/data
MAX_EPOCHS=${MAX_EPOCHS:-24}
REFIT_EPOCHS=${REFIT_EPOCHS:-20}

JOBS=${JOBS:-$(nproc)}
export BIN POSES DATA SEED

render() {  # NAME TRAJECTORY START FRAMES
  if [ -f "$DATA/sequences/$1/image_0/$(printf %06d $(($4 - 1))).png" ]; then return; fi
  "$BIN/vo-synth" "$DATA" --poses "$POSES/$2.txt" --start "$3" --frames "$4" --sequences "$1" \
    --seed "$SEED" --width 384 --height 128 --randomize --quiet >/dev/null
}
export -f render
DRIVES=()
synth() { DRIVES+=("$*"); }  # NAME TRAJECTORY START FRAMES, rendered below

echo "pretrained.sh: 1/4 rendering into $DATA" >&2
TRAIN=()
# Trajectory:stretches, about in proportion to each trajectory's length.
for spec in 00:6 02:6 03:2 05:4 08:5 09:3; do
  traj=${spec%%:*}
  count=${spec##*:}
  poses=$(grep -c . "$POSES/$traj.txt")
  for k in $(seq 0 $((count - 1))); do
    start=$(( (2 * k + 1) * (poses - FRAMES) / (2 * count) ))
    name=$(printf "t%s_%04d" "$traj" "$start")
    synth "$name" "$traj" "$start" "$FRAMES"
    TRAIN+=("$name")
  done
done
# The refit's extra training stretches (stage 3 only): midway between consecutive training
# stretches and after the last one, less the five within 30 frames of a turning window kept for
# validation (the 200 frames of 00, 02, 05, 08 and 09 that turn most outside the training
# stretches: from 2823, 2401, 743, 2463 and 927).
REFIT_TRAIN=()
for spec in 00:731 00:1463 00:2195 00:3659 00:4391 02:751 02:1503 02:3007 02:3759 02:4511 03:325 03:651 \
  05:1305 05:1958 05:2611 08:784 08:1568 08:3136 08:3921 09:480 09:1441; do
  name=$(printf "u%s_%04d" "${spec%%:*}" "${spec##*:}")
  synth "$name" "${spec%%:*}" "${spec##*:}" "$FRAMES"
  REFIT_TRAIN+=("$name")
done
synth v04 04 0 271
synth v02_2401 02 2401 200
synth v09_0927 09 927 200
synth h07 07 0 500
synth h10 10 0 500
# JOBS drives at a time, longest first (vo-synth is mostly one thread). A drive's world and looks
# depend on its name and the seed only, not on the order; a failed drive fails xargs and the recipe.
printf '%s\n' "${DRIVES[@]}" | sort -k4,4nr | xargs -P "$JOBS" -L 1 bash -c 'render "$@"' _

echo "pretrained.sh: 2/4 training" >&2
if [ -n "${RETRAIN:-}" ]; then rm -rf "$WORK/run" "$WORK/refit"; fi
# A no-op once MAX_EPOCHS epochs are done or the run stopped early.
if [ -f "$WORK/run/last.pt" ]; then
  "$BIN/vo-train" --resume --out "$WORK/run" --max-epochs "$MAX_EPOCHS"
else
  "$BIN/vo-train" --data "$DATA" --preset pretrained --train-seqs "$(IFS=,; echo "${TRAIN[*]}")" \
    --val-seqs v04,v02_2401,v09_0927 --cache-dir "$WORK/cache" --out "$WORK/run" --max-epochs "$MAX_EPOCHS"
fi

echo "pretrained.sh: 3/4 refitting the LSTM on the frozen encoder" >&2
if [ -f "$WORK/refit/last.pt" ]; then
  "$BIN/vo-train" --resume --out "$WORK/refit" --max-epochs "$REFIT_EPOCHS"
else
  "$BIN/vo-train" --data "$DATA" --preset pretrained --train-seqs "$(IFS=,; echo "${TRAIN[*]} ${REFIT_TRAIN[*]}" | tr ' ' ,)" \
    --val-seqs v04,v02_2401,v09_0927 --cache-dir "$WORK/cache" --out "$WORK/refit" \
    --init-from "$WORK/run/best.pt" --freeze-encoder --feature-norm standardize --lr 5e-4 --batch-size 4 \
    --angle-weight 300 --max-epochs "$REFIT_EPOCHS" --lr-patience 3 --early-stop-patience 8
fi

echo "pretrained.sh: 4/4 export, float16 weights and the int8 head into $OUT" >&2
"$BIN/vo-export" "$WORK/refit" --out "$WORK/export" --check-parity --data "$DATA" --sequence v04
"$BIN/python" -m deepvo.export.fp16 "$WORK/export" --checkpoint "$WORK/refit/best.pt" \
  --data "$DATA" --sequence v04 --out "$WORK/fp16"
# The int8 head beside the float32 one, behind its gate (vo-run --precision auto picks per CPU).
"$BIN/python" -m deepvo.export.quantize "$WORK/fp16" --data "$DATA" --sequence v04
# The model folder also holds the hand-written MODEL_CARD.md, so the export is copied in beside it.
mkdir -p "$OUT"
cp "$WORK/fp16"/* "$OUT/"
echo "pretrained.sh: done; score it with:" >&2
echo "  $BIN/python bench/accuracy.py --model $OUT --data $DATA --test-seqs h07,h10 --train-seqs 't*,u*' --out bench/results/pretrained_accuracy.json" >&2
