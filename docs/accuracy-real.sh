#!/bin/sh
# Usage: real.sh OUTDIR [extra local-fit flags]; prints one line per BROAD file.
B=${B:-target/release/trunkcal}; O=$1; shift
mkdir -p "$O"
for f in ../shared/real/*.csv ../shared/real/fast/*.csv; do
  n=$(basename "$f" .csv)
  for s in exact paper; do
    $B local fit --train "$f" --method mocap --solver $s "$@" --out "$O/$n.$s.json" >/dev/null 2>"$O/$n.$s.err" || { echo "$n $s: fit failed: $(cat "$O/$n.$s.err")"; continue; }
    $B local evaluate --calibration "$O/$n.$s.json" --test "$f" --json > "$O/$n.$s.eval.json"
  done
  jq -r --arg n "$n" --slurpfile p "$O/$n.paper.eval.json" --slurpfile c "$O/$n.exact.json" '
    def m(k): (.fusion[k].pitch.rmse_deg + .fusion[k].roll.rmse_deg)/2;
    ($p[0] | m("weighted")) as $paper |
    "\($n)\t\($c[0].sensors[0].wahba.conditioning*10000|round/10000)\t\(.samples)\tpaper-weighted \($paper*1000|round/1000)\texact-weighted \(m("weighted")*1000|round/1000)\tdefault(\(.default_fusion)) \(m(.default_fusion)*1000|round/1000)\tratio \((m(.default_fusion)/$paper)*1000|round/1000)\twarnings \($c[0].warnings|length)"
  ' "$O/$n.exact.eval.json"
done
