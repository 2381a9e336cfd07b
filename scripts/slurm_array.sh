#!/usr/bin/env bash
# Run a rims pipeline as a Slurm job array: N jobs each locate a share of the cycles
# (`rims run --shard I/N`, cycle c goes to shard c mod N), then one job, started only when every
# shard succeeded, merges them and runs link → profiles → statistics → fit → figures → report.
#
#   scripts/slurm_array.sh PIPELINE.toml N [OUT]        # submit (from a login node)
#
# Example: 2,000 scans in 32 jobs of 8 cores and 40 GB each:
#   RIMS_SBATCH="--cpus-per-task=8 --mem=40G --time=04:00:00" scripts/slurm_array.sh pipelines/shearbox.toml 32
#
# Every shard writes into the same OUT on the shared file system (cache/locate/cycle_*.{csv,json},
# atomic writes, disjoint cycles), so the merge job reads them where they are. With node-local
# scratch instead, give each shard its own --out and merge with `rims run P --out OUT --merge S0 S1 …`.
# A failed or killed shard is simply resubmitted (sbatch --array=I with the same exports, see
# scripts/slurm_e2e.sh): it redoes only the cycles it had not finished; then submit the merge again.
set -euo pipefail

RIMS=${RIMS:-rims}

if [[ -n "${RIMS_SHARD_OF:-}" ]]; then
    # Inside one array task: the pipeline, shard count and output folder come from the submitter.
    exec "$RIMS" run "$RIMS_PIPELINE" --out "$RIMS_OUT" --shard "${SLURM_ARRAY_TASK_ID}/${RIMS_SHARD_OF}" --quiet
fi

if [[ $# -lt 2 ]]; then
    echo "usage: $0 PIPELINE.toml N [OUT]" >&2
    exit 2
fi
pipeline=$(realpath "$1")
n=$2
out=${3:-}
if ! [[ "$n" =~ ^[1-9][0-9]*$ ]]; then
    echo "$0: N must be a whole number ≥ 1, got '$n'" >&2
    exit 2
fi
if [[ -z "$out" ]]; then
    # The pipeline file's own `out`, relative to the file.
    rel=$(sed -n 's/^out *= *"\(.*\)".*/\1/p' "$pipeline" | head -n 1)
    if [[ -z "$rel" ]]; then
        echo "$0: $pipeline names no out; give OUT" >&2
        exit 2
    fi
    case "$rel" in
        /*) out=$rel ;;
        *) out=$(dirname "$pipeline")/$rel ;;
    esac
fi
out=$(realpath -m "$out")
# Logs beside OUT, not in it: rims takes only a new, empty or own output folder.
logs="${out}.slurm-logs"
mkdir -p "$logs"

# shellcheck disable=SC2086 # RIMS_SBATCH is a list of options
array=$(sbatch --parsable ${RIMS_SBATCH:-} --job-name=rims-locate --array=0-$((n - 1)) \
    --output="$logs/locate-%a.log" \
    --export=ALL,RIMS_SHARD_OF="$n",RIMS_PIPELINE="$pipeline",RIMS_OUT="$out",RIMS="$RIMS" \
    "$0")
# shellcheck disable=SC2086
# afterany, not afterok: after a failed shard the merge job still runs, and says which cycles no
# shard located (writing no result) instead of waiting forever on a dependency never satisfied.
merge=$(sbatch --parsable ${RIMS_SBATCH:-} --job-name=rims-merge --dependency=afterany:"$array" \
    --output="$logs/merge.log" \
    --wrap="\"$RIMS\" run \"$pipeline\" --out \"$out\" --merge --quiet")
echo "submitted locate array $array ($n shards) and merge job $merge; results in $out"
