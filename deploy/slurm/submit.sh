#!/bin/bash
# Submits a plan made by `s2smvs plan` to Slurm: the chunks as array jobs (one task per
# chunk, at most S2SMVS_MAX_ARRAY tasks per array, since Slurm's MaxArraySize defaults to
# 1001), then the fuse job with --dependency=afterok on all of them. Prints the job ids.
#
#   deploy/slurm/submit.sh DIR/plan.json [sbatch options for both, e.g. --partition=gpu]
#
# Environment: S2SMVS (the binary, default s2smvs on PATH; give an absolute path),
# S2SMVS_GPUS_PER_TASK (default 1; 0 asks for none), S2SMVS_ARRAY_LIMIT (tasks running at
# once, default unlimited), S2SMVS_MAX_ARRAY (default 1000), S2SMVS_LOGS (folder for the
# jobs' output, default the current one).
set -euo pipefail
plan=${1:?usage: submit.sh DIR/plan.json [sbatch options...]}
shift
here=$(cd "$(dirname "$0")" && pwd)
plan=$(realpath "$plan")
dir=$(dirname "$plan")
chunks=$(sed -n 's/^  "chunk_count": \([0-9][0-9]*\),$/\1/p' "$plan")
if [ -z "$chunks" ]; then
    echo "submit.sh: $plan has no chunk_count line: is it a plan written by s2smvs plan?" >&2
    exit 1
fi
gpus=${S2SMVS_GPUS_PER_TASK:-1}
gpu_options=()
if [ "$gpus" -gt 0 ]; then gpu_options=(--gres="gpu:$gpus"); fi
max=${S2SMVS_MAX_ARRAY:-1000}
logs=${S2SMVS_LOGS:-$PWD}
limit=${S2SMVS_ARRAY_LIMIT:+%$S2SMVS_ARRAY_LIMIT}
arrays=()
for ((offset = 0; offset < chunks; offset += max)); do
    tasks=$((chunks - offset < max ? chunks - offset : max))
    job=$(sbatch --parsable "${gpu_options[@]}" --array="0-$((tasks - 1))$limit" \
        --output="$logs/%x-%A_%a.out" \
        --export="ALL,S2SMVS_PLAN=$plan,S2SMVS_CHUNK_OFFSET=$offset" "$@" "$here/chunk.sbatch")
    arrays+=("${job%%;*}")
done
dependency=$(IFS=:; echo "afterok:${arrays[*]}")
fuse=$(sbatch --parsable --dependency="$dependency" --output="$logs/%x-%j.out" \
    --export="ALL,S2SMVS_DIR=$dir" "$@" "$here/fuse.sbatch")
echo "chunks=$chunks arrays=${arrays[*]} fuse=${fuse%%;*}"
