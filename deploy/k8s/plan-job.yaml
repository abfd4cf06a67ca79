# s2smvs plan: checks every input and writes /data/run/plan.json. Its log's first line
# says how many chunks the plan has ("Planned V views in K chunk(s) ..."): chunks-job.yaml's
# completions. It checks the chunks against the adapter it runs on, so it asks for a GPU
# like the chunks do.
apiVersion: batch/v1
kind: Job
metadata:
  name: s2smvs-plan
  labels:
    app.kubernetes.io/name: s2smvs
    app.kubernetes.io/component: plan
spec:
  backoffLimit: 2
  template:
    metadata:
      labels:
        app.kubernetes.io/name: s2smvs
        app.kubernetes.io/component: plan
    spec:
      restartPolicy: Never
      containers:
        - name: plan
          image: registry.example.com/s2smvs:0.1.0
          args: ["plan", "--colmap", "/data/scene/sparse", "--images", "/data/scene/images",
                 "--out", "/data/run", "--overwrite"]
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
