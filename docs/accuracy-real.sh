#!/bin/sh
# Usage: accuracy-real.sh OUTDIR [extra local-fit flags]; prints one line per
# BROAD file (Laidig et al., Data 6(7):72, 2021), then the mean ratios.
# Every ratio is to the paper method fitted WITHOUT the extra flags (paper
# solver, weighted average, nothing else), so flags such as --bias cv cannot
# move the denominator; with flags, "today" is the exact fit without them and
# "vs-today" the default's change against it (docs/accuracy.md §10 and §14's
# rule 1 read these columns).
B=${B:-target/release/trunkcal}; O=$1; shift
mkdir -p "$O"
fit() { # name file solver tag [flags]
  n=$1 f=$2 s=$3 t=$4; shift 4
  $B local fit --train "$f" --method mocap --solver "$s" "$@" --out "$O/$n.$t.json" >/dev/null 2>"$O/$n.$t.err" || { echo "$n $t: fit failed: $(cat "$O/$n.$t.err")" >&2; return 1; }
  $B local evaluate --calibration "$O/$n.$t.json" --test "$f" --json > "$O/$n.$t.eval.json"
}
for f in ../shared/real/*.csv ../shared/real/fast/*.csv; do
  n=$(basename "$f" .csv)
  case $f in */fast/*) k=fast ;; *) k=slow ;; esac
  fit "$n" "$f" exact exact "$@" || continue
  fit "$n" "$f" paper paper "$@" || continue
  if [ $# -gt 0 ]; then
    fit "$n" "$f" paper paper0 || continue
    fit "$n" "$f" exact exact0 || continue
  else
    cp "$O/$n.paper.eval.json" "$O/$n.paper0.eval.json"; cp "$O/$n.exact.eval.json" "$O/$n.exact0.eval.json"
  fi
  jq -r --arg n "$n" --arg k "$k" --slurpfile p "$O/$n.paper0.eval.json" --slurpfile t "$O/$n.exact0.eval.json" \
     --slurpfile q "$O/$n.paper.eval.json" --slurpfile c "$O/$n.exact.json" '
    def m(k): (.fusion[k].pitch.rmse_deg + .fusion[k].roll.rmse_deg)/2;
    def r3: .*1000|round/1000;
    ($p[0] | m("weighted")) as $paper | ($t[0] | m(.default_fusion)) as $today |
    ($c[0].bias // null) as $b |
    "\($n)\t\($k)\t\($c[0].sensors[0].wahba.conditioning*10000|round/10000)\t\(.samples)\tpaper-weighted \($paper|r3)\tpaper-weighted(flags) \($q[0] | m("weighted")|r3)\texact-weighted \(m("weighted")|r3)\tdefault(\(.default_fusion)) \(m(.default_fusion)|r3)\tratio \((m(.default_fusion)/$paper)|r3)\tvs-paper \((m(.default_fusion)-$paper)|r3)\ttoday \($today|r3)\tvs-today \((m(.default_fusion)-$today)|r3)\tlambda \(if $b == null then "-" else ($b.lambda // "none") end)\twarnings \($c[0].warnings|length)\tR \(m(.default_fusion)/$paper)"
  ' "$O/$n.exact.eval.json"
done | tee "$O/lines.tsv"
# Means of the unrounded ratios (the last column) over the slow, fast and all files.
awk -F'\t' '{ r = $NF; sub(/^R /, "", r); s[$2] += r; c[$2]++; a += r; n++ }
  END { if (n) printf "mean ratio\tslow %.4f (%d)\tfast %.4f (%d)\tall %.4f (%d)\n", s["slow"]/c["slow"], c["slow"], s["fast"]/c["fast"], c["fast"], a/n, n }' "$O/lines.tsv"
