# Shared storage for a run: the photos, the COLMAP model and the output folder, mounted by
# every pod at /data. ReadWriteMany: chunks run on several nodes at once. Set the storage
# class to one of your cluster's that offers ReadWriteMany (NFS, CephFS, a cloud file store).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: s2smvs-data
  labels:
    app.kubernetes.io/name: s2smvs
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 200Gi
