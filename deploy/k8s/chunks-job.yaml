# The chunks of /data/run/plan.json: an Indexed Job, one pod per chunk, the pod's
# JOB_COMPLETION_INDEX its chunk. Set completions to the plan's chunk_count and
# parallelism to the GPUs the run may use. A chunk is idempotent and crash-safe, so a
# failed or evicted pod is simply run again (backoffLimitPerIndex tries per chunk).
apiVersion: batch/v1
kind: Job
metadata:
  name: s2smvs-chunks
  labels:
    app.kubernetes.io/name: s2smvs
    app.kubernetes.io/component: chunks
spec:
  completionMode: Indexed
  completions: 3
  parallelism: 3
  backoffLimitPerIndex: 2
  template:
    metadata:
      labels:
        app.kubernetes.io/name: s2smvs
        app.kubernetes.io/component: chunks
    spec:
      restartPolicy: Never
      containers:
        - name: chunk
          image: registry.example.com/s2smvs:0.1.0
          command: ["/bin/sh", "-c"]
          args: ['exec s2smvs reconstruct --plan /data/run/plan.json --chunk "$JOB_COMPLETION_INDEX"']
          env:
            - name: NVIDIA_DRIVER_CAPABILITIES
              value: "compute,graphics,utility"
          resources:
            limits:
              nvidia.com/gpu: 1
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: s2smvs-data
