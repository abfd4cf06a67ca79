#!/bin/bash
# Fuses the finished chunks of an s2s-mvs plan; submit.sh submits it after the chunks'
# array jobs with --dependency=afterok (see README.md). Needs no GPU.
# Environment: S2SMVS_DIR (the plan's folder, required), S2SMVS (the binary).
#SBATCH --job-name=s2smvs-fuse
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=8
set -euo pipefail
: "${S2SMVS_DIR:?set S2SMVS_DIR to the folder of plan.json}"
exec "${S2SMVS:-s2smvs}" fuse "$S2SMVS_DIR"
