#!/usr/bin/env bash
# Benchmark of `rims locate` on the paper-scale scene (box 51 × 37 × 87 mm, d = 4 and 8 mm, Φ = 0.5,
# 0.2 mm voxels, default renderer effects), next to the raw read of the same stack (`rims inspect`) and
# the peers trackpy.locate and threshold + distance transform + peaks (scripts/peers.py, in a virtual
# environment this script makes). Everything is scored by `rims score`; times and peak memory are
# whole-process figures from /usr/bin/time, median of RUNS runs, all in one run of this script.
#
#   scripts/bench_locate.sh            # OUT=out/bench RUNS=3 PEERS=1
#   STACK=path/stack.tif VOXEL=0.2,0.2,0.2 BIN=2 scripts/bench_locate.sh
#                                      # a scan with truth.csv beside it (e.g. the independent
#                                      # reference scans of scripts/accuracy_independent.sh);
#                                      # BIN=2: the peers run on the 2× binned scan
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-out/bench}
RUNS=${RUNS:-3}
PEERS=${PEERS:-1}
SCENE=${SCENE:-"--box 51,37,87 --voxel 0.2,0.2,0.2 --diameters 4,8 --phi 0.5 --seed 1"}
VOXEL=${VOXEL:-$(echo "$SCENE" | sed -E 's/.*--voxel ([^ ]+).*/\1/')}
DIAM=${DIAM:-$(echo "$SCENE" | sed -E 's/.*--diameters ([^ ]+).*/\1/')}
BIN=${BIN:-1}
mkdir -p "$OUT"
cargo build --release --quiet
RIMS=${RIMS:-target/release/rims}
if [ -n "${STACK:-}" ]; then
  TRUTH="$(dirname "$STACK")/truth.csv"
  SCENE="$STACK"
else
  # shellcheck disable=SC2086
  $RIMS render "$OUT/scene" $SCENE --quiet
  STACK="$OUT/scene/stack.tif"
  TRUTH="$OUT/scene/truth.csv"
fi

if [ "$PEERS" = 1 ]; then
  VENV=scripts/.venv
  [ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
  "$VENV/bin/python" -c "import trackpy, tifffile, scipy" 2>/dev/null ||
    "$VENV/bin/pip" install --quiet trackpy tifffile scipy numpy pandas
fi

# run NAME CMD...: time RUNS runs, keep the median wall time and the largest peak RSS.
run() {
  local name=$1
  shift
  : >"$OUT/$name.times"
  for _ in $(seq "$RUNS"); do
    /usr/bin/time -f "%e %M" -o "$OUT/$name.t" "$@" >/dev/null 2>"$OUT/$name.err" || {
      echo "$name failed:" >&2
      cat "$OUT/$name.err" >&2
      return 1
    }
    cat "$OUT/$name.t" >>"$OUT/$name.times"
  done
  sort -n "$OUT/$name.times" | awk -v n="$RUNS" '{t[NR]=$1; if ($2>m) m=$2} END {print t[int((n+1)/2)], m}' >"$OUT/$name.summary"
}

run read $RIMS inspect "$STACK"
run rims $RIMS locate "$STACK" --voxel "$VOXEL" --diameters "$DIAM" --out "$OUT/rims.csv" --quiet
if [ "$PEERS" = 1 ]; then
  run trackpy "$VENV/bin/python" scripts/peers.py trackpy "$STACK" --voxel "$VOXEL" --diameters "$DIAM" --out "$OUT/trackpy.csv" --bin "$BIN"
  run dtpeak "$VENV/bin/python" scripts/peers.py dtpeak "$STACK" --voxel "$VOXEL" --diameters "$DIAM" --out "$OUT/dtpeak.csv" --bin "$BIN"
fi

voxels=$($RIMS inspect "$STACK" | sed -E 's/.*: ([0-9]+) × ([0-9]+) × ([0-9]+) voxels.*/\1 \2 \3/' | awk '{print $1*$2*$3}')
read_t=$(cut -d' ' -f1 "$OUT/read.summary")
echo "# locate benchmark: $(nproc) cores, $RUNS runs each (median time, max peak RSS), $(date -u +%F)"
echo "# scene: $SCENE ($voxels voxels; peers on ${BIN}× binned voxels)"
printf "%-8s %9s %9s %11s %9s %9s %10s %10s\n" method time_s vs_read peak_MB B/voxel F1_small F1_large RMSE_vox
for m in read rims trackpy dtpeak; do
  [ -f "$OUT/$m.summary" ] || continue
  read -r t mem <"$OUT/$m.summary"
  if [ "$m" = read ]; then
    f1s=-; f1l=-; rmse=-
  else
    json=$($RIMS score "$TRUTH" "$OUT/$m.csv" --voxel "$VOXEL" --json)
    f1s=$(echo "$json" | python3 -c 'import json,sys; s=json.load(sys.stdin)["species"]; print("%.5f" % s[0]["f1"])')
    f1l=$(echo "$json" | python3 -c 'import json,sys; s=json.load(sys.stdin)["species"]; print("%.5f" % s[-1]["f1"])')
    rmse=$(echo "$json" | python3 -c 'import json,sys; s=json.load(sys.stdin)["species"]; print("%.4f/%.4f" % tuple(max(x["rmse_voxels"]) for x in (s[0], s[-1])))')
  fi
  printf "%-8s %9.2f %9.1f %11.0f %9.1f %9s %9s %10s\n" "$m" "$t" "$(echo "$t / $read_t" | bc -l)" "$(echo "$mem / 1024" | bc -l)" "$(echo "$mem * 1024 / $voxels" | bc -l)" "$f1s" "$f1l" "$rmse"
done
