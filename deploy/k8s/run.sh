#!/bin/bash
# Runs a whole reconstruction on Kubernetes: plan, the chunks (completions set from the
# plan's chunk count), then fusion once every chunk has completed. Assumes storage.yaml is
# applied and /data/scene holds the photos and the COLMAP model. TIMEOUT (default 24h)
# bounds each wait.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
timeout=${TIMEOUT:-24h}
kubectl apply -f "$here/plan-job.yaml"
kubectl wait --for=condition=complete --timeout="$timeout" job/s2smvs-plan
chunks=$(kubectl logs job/s2smvs-plan | sed -n 's/^Planned [0-9]* views in \([0-9]*\) chunk(s).*/\1/p')
[ -n "$chunks" ] || { echo "run.sh: the plan job's log gives no chunk count" >&2; exit 1; }
sed -e "s/^  completions: .*/  completions: $chunks/" -e "s/^  parallelism: .*/  parallelism: ${PARALLELISM:-$chunks}/" \
    "$here/chunks-job.yaml" | kubectl apply -f -
kubectl wait --for=condition=complete --timeout="$timeout" job/s2smvs-chunks
kubectl apply -f "$here/fuse-job.yaml"
kubectl wait --for=condition=complete --timeout="$timeout" job/s2smvs-fuse
kubectl logs job/s2smvs-fuse
