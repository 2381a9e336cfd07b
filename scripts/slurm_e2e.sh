#!/usr/bin/env bash
# Issue 15's check on the real engine: a one-node Slurm (scripts/slurm_local.sh) runs a 24-cycle
# experiment through scripts/slurm_array.sh (a job array of N shards, then a dependent merge job),
# and the merged folder must equal a single `rims run` byte for byte. Then the failure cases: a shard
# cancelled (scancel) mid-run makes the merge job name the cycles no shard located and write no
# result; the shard resubmitted resumes from its cache, and the merge submitted again completes and
# equals the single run too.
#
#   scripts/slurm_e2e.sh            # N=4 shards, CYCLES=24, in WORK=/tmp/rims-slurm-e2e
#   scripts/slurm_local.sh down     # afterwards, to stop the daemons
set -euo pipefail
cd "$(dirname "$0")/.."
N=${N:-4}
CYCLES=${CYCLES:-24}
work=${WORK:-/tmp/rims-slurm-e2e}
t0=$(date +%s)
step() { echo "[$(($(date +%s) - t0)) s] $*"; }

scripts/slurm_local.sh up
export SLURM_CONF=${SLURM_LOCAL:-/tmp/rims-slurm}/slurm.conf
cargo build --release --locked --quiet
export RIMS=$PWD/target/release/rims

rm -rf "$work" "$work".*
mkdir -p "$work/scans"
# The experiment as a scanner leaves it: one stack per cycle in a folder.
"$RIMS" render "$work/scans" --box 30,30,36 --voxel 0.3,0.3,0.3 --diameters 2,4 --phi 0.5 --fraction 0.45 \
    --cycles "$CYCLES" --sr 0.08 --rms-step 0.5 --seed 7 --quiet
cat > "$work/exp.toml" <<EOF
name = "slurm-e2e"
out = "out"
[input]
folder = "scans"
[geometry]
voxel = [0.3, 0.3, 0.3]
box = [30.0, 30.0, 36.0]
diameters = [2.0, 4.0]
[preprocess]
polarity = "dark"
[stats]
bootstrap = 20
EOF
step "rendered $CYCLES cycles"

# Wait for a job (or array) to leave the queue; print its final state(s).
wait_job() {
    while squeue -h -j "$1" 2>/dev/null | grep -q .; do sleep 1; done
    scontrol show job "$1" 2>/dev/null | sed -n 's/.*JobState=\([A-Z_]*\).*/\1/p' | sort | uniq -c | tr '\n' ' '
}
# Every result file of two output folders equal (caches, run records and the lock differ by design).
same() {
    diff -r --exclude=cache --exclude='run*.json' --exclude=.lock "$1" "$2" >/dev/null ||
        { echo "FAIL: $2 differs from $1" >&2; diff -rq --exclude=cache --exclude='run*.json' --exclude=.lock "$1" "$2" >&2; exit 1; }
}
submit() {
    RIMS_SBATCH="--cpus-per-task=1" scripts/slurm_array.sh "$work/exp.toml" "$N" "$1" |
        sed -n 's/submitted locate array \([0-9]*\) .* merge job \([0-9]*\);.*/\1 \2/p'
}

"$RIMS" run "$work/exp.toml" --out "$work/single" --quiet
step "single run done"

# 1. The array and its merge job.
read -r array merge < <(submit "$work/array")
step "submitted array $array ($N shards), merge $merge"
echo "  array: $(wait_job "$array")"
echo "  merge: $(wait_job "$merge")"
same "$work/single" "$work/array"
step "OK: merged result equals the single run byte for byte"

# 2. Shard 0 cancelled once it has located a cycle: the merge job (afterany) names what is missing.
read -r array merge < <(submit "$work/cancel")
# (Shard 0 has 6 cycles of ~1.5 s each: cancelled after its first, it cannot have finished.)
for _ in $(seq 1 600); do
    [[ -e "$work/cancel/cache/locate/cycle_000000.json" ]] && break
    squeue -h -j "${array}_0" 2>/dev/null | grep -q . || { echo "FAIL: shard 0 ended before its first cycle" >&2; exit 1; }
    sleep 0.2
done
[[ -e "$work/cancel/cache/locate/cycle_000000.json" ]] || { echo "FAIL: shard 0 located nothing in 120 s" >&2; exit 1; }
scancel "${array}_0"
step "cancelled shard 0 of array $array after its first cycle"
echo "  array: $(wait_job "$array")"
echo "  merge: $(wait_job "$merge")"
log="$work/cancel.slurm-logs/merge.log"
grep -q "were located by no shard" "$log" || { echo "FAIL: the merge job did not name the missing cycles" >&2; cat "$log" >&2; exit 1; }
[[ ! -e "$work/cancel/report.md" && ! -e "$work/cancel/positions.csv" ]] || { echo "FAIL: a partial result was written" >&2; exit 1; }
step "OK: merge job refused: $(grep -o '[0-9]* cycle(s) were located by no shard ([^)]*)' "$log")"

# 3. Shard 0 resubmitted alone resumes from its cache, then the merge again.
again=$(sbatch --parsable --cpus-per-task=1 --job-name=rims-locate --array=0 \
    --output="$work/cancel.slurm-logs/locate-0-again.log" \
    --export=ALL,RIMS_SHARD_OF="$N",RIMS_PIPELINE="$work/exp.toml",RIMS_OUT="$work/cancel",RIMS="$RIMS" \
    scripts/slurm_array.sh)
echo "  resubmitted shard 0: $(wait_job "$again")"
reused=$(python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(len(r['reused']), len(r['located']))" \
    "$work/cancel/run-shard-0-of-$N.json")
read -r n_reused n_located <<<"$reused"
[[ $n_reused -ge 1 ]] || { echo "FAIL: the resubmitted shard reused nothing from its cache" >&2; exit 1; }
step "OK: shard 0 resumed: $n_reused cycle(s) from its cache, $n_located located"
merge=$(sbatch --parsable --cpus-per-task=1 --job-name=rims-merge --dependency=afterok:"$again" \
    --output="$work/cancel.slurm-logs/merge-again.log" \
    --wrap="\"$RIMS\" run \"$work/exp.toml\" --out \"$work/cancel\" --merge --quiet")
echo "  merge: $(wait_job "$merge")"
same "$work/single" "$work/cancel"
step "OK: the resumed experiment equals the single run byte for byte; all checks passed"
