#!/usr/bin/env bash
# Regenerates the figures in docs/figures/ with the release binaries: the
# demo's Figures 5-7 (seed 1), the posture of a simulated day of wear, and
# the drift figure of the 60-day long-term scenario (the third sensor
# migrating from day 20, the fifth jumping 12° on day 45). Run from the
# repository root after `cargo build --release -p trunkcal-cli -p trunkcal-server`.
set -euo pipefail
B=${B:-target/release}
OUT=docs/figures
W=$(mktemp -d)
trap 'kill $SRV 2>/dev/null || true; rm -rf "$W"' EXIT
PORT=${PORT:-50977}
export TRUNKCAL_SERVER=http://127.0.0.1:$PORT

# Figures 5-7 from the in-process demo.
$B/trunkcal demo --seed 1 --out "$W/demo" >/dev/null
cp "$W"/demo/{pitch,roll,weights}.png "$OUT/"

# A server that accepts the simulated months (they start today and lie ahead).
$B/trunkcal-server --db "$W/db" --insecure-local --listen 127.0.0.1:$PORT \
    --max-recording-skew-seconds 8640000 2>"$W/server.log" &
SRV=$!
$B/trunkcal ping --wait 30s >/dev/null
$B/trunkcal local simulate --seed 2 --long-term --days 60 --out "$W/months" >/dev/null
R=$($B/trunkcal recipients create --code SCI-012 --name "Recipient 12" \
      --sensors s1:right-chest,s2:left-chest,s3:right-front-abdomen,s4:left-front-abdomen,s5:right-back-abdomen,s6:left-back-abdomen)
day0=$(date -u +%s)
S=$($B/trunkcal sessions upload "$W/months/initial_mocap.csv" --recipient SCI-012 --kind mocap)
$B/trunkcal calibrate --recipient SCI-012 --train "$S" --trials 0-2 --test "$S" --test-trials 3-5 --method mocap --wait >/dev/null
$B/trunkcal calibrations activate "$R/calibrations/1" >/dev/null
for f in "$W"/months/wear_day*.csv; do
  d=$(basename "$f" .csv); d=$((10#${d#wear_day}))
  at=$(date -u -d "@$((day0 + d * 86400 + 3600))" +%Y-%m-%dT%H:%M:%SZ)
  $B/trunkcal sessions upload "$f" --recipient SCI-012 --kind wear --recorded-at "$at" >/dev/null
done
$B/trunkcal plot drift --recipient SCI-012 --out "$W/drift" >/dev/null
cp "$W/drift/drift.png" "$OUT/"
WEAR=$($B/trunkcal --json sessions list --recipient SCI-012 --kind wear | python3 -c 'import json,sys; print(json.load(sys.stdin)[-1]["name"])')
$B/trunkcal plot --session "$WEAR" --out "$W/posture" >/dev/null
cp "$W/posture/posture.png" "$OUT/"
echo "wrote $OUT/{pitch,roll,weights,drift,posture}.png"
