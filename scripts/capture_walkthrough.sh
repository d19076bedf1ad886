#!/usr/bin/env bash
# Capture to poses: the commands of README's "Capture to poses (walkthrough)", in order.
#
#   scripts/capture_walkthrough.sh DIR WORK
#
# DIR: a finished `make selfsup-cpu OUT=DIR` (read only: DIR/capture, DIR/detector, DIR/student_lower and
# the teacher, DIR/teacher or TEACHER=TDIR). WORK: a new folder for everything this writes.
# The capture-like render's raw mosaics are exported as a 12-bit camera saves them, ingested like real
# captures (no ground truth, no models/), detected, posed by the teacher, the student is fine-tuned on
# the unlabelled train captures and poses the test captures, and both are scored against DIR/capture's
# ground truth. Environment: TEACHER (default DIR/teacher), FT_STEPS (600), UNTIL=ingest stops after
# the ingest (the tests run that far).
set -euo pipefail
[ $# -eq 2 ] || { echo "usage: $0 DIR WORK" >&2; exit 2; }
mkdir -p "$2"
DIR=$(cd "$1" && pwd)
WORK=$(cd "$2" && pwd)
TEACHER=${TEACHER:-$DIR/teacher}
case $TEACHER in /*) ;; *) TEACHER=$PWD/$TEACHER ;; esac
FT_STEPS=${FT_STEPS:-600}
cd "$(dirname "$0")/.."  # the repository root: the commands below are README's
if [ -d .venv/bin ]; then export PATH="$PWD/.venv/bin:$PATH"; fi

# 1. the capture-like splits as a 12-bit camera saves them (msb PNG mosaics) + their camera files
python scripts/export_capture.py "$DIR/capture" --split train --out "$WORK/src_train" --camera-out "$WORK/camera_train.yaml"
python scripts/export_capture.py "$DIR/capture" --split test --out "$WORK/src_test" --camera-out "$WORK/camera_test.yaml"

# 2. ingest them like real captures (one SRC folder per scene, in order), then copy the objects'
#    models in: captures have none, and predict / finetune need them
polar6d ingest "$WORK"/src_train/*/ --out "$WORK/captures_train" --camera "$WORK/camera_train.yaml" --split train --no-progress
polar6d ingest "$WORK"/src_test/*/ --out "$WORK/captures_test" --camera "$WORK/camera_test.yaml" --split test --no-progress
mkdir -p "$WORK/captures_train/models" "$WORK/captures_test/models"
cp -r "$DIR/capture/models/." "$WORK/captures_train/models/"
cp -r "$DIR/capture/models/." "$WORK/captures_test/models/"
if [ "${UNTIL:-}" = ingest ]; then echo "capture_walkthrough: stopped after the ingest (UNTIL=ingest)"; exit 0; fi

# 3. 2D detections from the raw mosaics (the detector make selfsup-cpu trained)
polar6d detect predict --checkpoint "$DIR/detector/checkpoints/best.pt" --data "$WORK/captures_train" --split train --source raw --out "$WORK/detections_train.json"
polar6d detect predict --checkpoint "$DIR/detector/checkpoints/best.pt" --data "$WORK/captures_test" --split test --source raw --out "$WORK/detections_test.json"

# 4. the teacher's poses of the test captures
polar6d predict --checkpoint "$TEACHER/run/checkpoints/best.pt" --data "$WORK/captures_test" --split test --detections "$WORK/detections_test.json" --source raw --out "$WORK/results_teacher.csv"

# 5. S2P3: fine-tune the synthetic-only student on the unlabelled train captures
polar6d finetune --teacher "$TEACHER/run/checkpoints/best.pt" --student "$DIR/student_lower/checkpoints/best.pt" --data "$WORK/captures_train" --split train --detections "$WORK/detections_train.json" --source raw --steps "$FT_STEPS" --out "$WORK/student_selfsup"

# 6. the fine-tuned student's poses of the test captures (its weights averaged over the final steps: average.pt)
polar6d predict --checkpoint "$WORK/student_selfsup/checkpoints/average.pt" --data "$WORK/captures_test" --split test --detections "$WORK/detections_test.json" --source raw --out "$WORK/results_selfsup.csv"

# 7. score both against the rendered ground truth (the captures have none; scene and image ids match)
polar6d evaluate --data "$DIR/capture" --split test --results "$WORK/results_teacher.csv" --min-visib 0.1 --json "$WORK/eval_teacher.json"
polar6d evaluate --data "$DIR/capture" --split test --results "$WORK/results_selfsup.csv" --min-visib 0.1 --json "$WORK/eval_selfsup.json"
