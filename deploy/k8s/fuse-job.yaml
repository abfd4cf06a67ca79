# Fuses the chunks of /data/run/plan.json into points.ply and report.json, once
# s2smvs-chunks has completed (run.sh waits for it). Refuses, naming them, chunks that
# are missing or incomplete. Needs no GPU: fusion runs on the CPU, in memory bounded by
# the plan's fusion_cache_views views.
apiVersion: batch/v1
kind: Job
metadata:
  name: s2smvs-fuse
  labels:
    app.kubernetes.io/name: s2smvs
    app.kubernetes.io/component: fuse
spec:
  backoffLimit: 2
  template:
    metadata:
      labels:
        app.kubernetes.io/name: s2smvs
        app.kubernetes.io/component: fuse
    spec:
      restartPolicy: Never
      containers:
        - name: fuse
          image: registry.example.com/s2smvs:0.1.0
          args: ["fuse", "/data/run"]
          resources:
            requests:
              cpu: "8"
              memory: 8Gi
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: s2smvs-data
