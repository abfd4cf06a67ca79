#!/bin/bash
# One chunk of an s2s-mvs plan per array task; submit.sh submits it (see README.md).
# Environment: S2SMVS_PLAN (DIR/plan.json, required), S2SMVS_CHUNK_OFFSET (added to the
# array index, default 0), S2SMVS (the binary, default s2smvs on PATH), S2SMVS_RETRIES
# (tries after the first, default 2), S2SMVS_RETRY_DELAY (seconds, default 10).
#SBATCH --job-name=s2smvs-chunk
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=4
#SBATCH --requeue
set -uo pipefail
: "${S2SMVS_PLAN:?set S2SMVS_PLAN to DIR/plan.json}"
chunk=$((${S2SMVS_CHUNK_OFFSET:-0} + SLURM_ARRAY_TASK_ID))
attempt=0
# A chunk is idempotent and crash-safe: trying it again after any failure is safe, and
# one that is complete already (a requeued task) returns at once.
until "${S2SMVS:-s2smvs}" reconstruct --plan "$S2SMVS_PLAN" --chunk "$chunk"; do
    status=$?
    attempt=$((attempt + 1))
    # Status 2 is a wrong command line or chunk index: another try cannot help.
    if [ "$status" -eq 2 ] || [ "$attempt" -gt "${S2SMVS_RETRIES:-2}" ]; then
        echo "chunk $chunk: failed with status $status after $attempt attempt(s)" >&2
        exit "$status"
    fi
    echo "chunk $chunk: attempt $attempt failed with status $status; trying again" >&2
    sleep "${S2SMVS_RETRY_DELAY:-10}"
done
