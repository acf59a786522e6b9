# Checkpoints (policy, world model, critic), read-only on the GPU worker pods. Fill it out of band.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: robocritic-models
spec:
  accessModes: ["ReadOnlyMany"]
  resources:
    requests:
      storage: 200Gi
