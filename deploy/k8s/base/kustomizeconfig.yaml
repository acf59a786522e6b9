# Teach kustomize where a RayService names ConfigMaps, Secrets and images, so the generated (hashed)
# settings ConfigMap name and the `images:` tag reach the Ray pods too.
nameReference:
  - kind: ConfigMap
    fieldSpecs:
      - kind: RayService
        path: spec/rayClusterConfig/headGroupSpec/template/spec/volumes/configMap/name
      - kind: RayService
        path: spec/rayClusterConfig/workerGroupSpecs/template/spec/volumes/configMap/name
  - kind: Secret
    fieldSpecs:
      - kind: RayService
        path: spec/rayClusterConfig/headGroupSpec/template/spec/containers/env/valueFrom/secretKeyRef/name
      - kind: RayService
        path: spec/rayClusterConfig/workerGroupSpecs/template/spec/containers/env/valueFrom/secretKeyRef/name
images:
  - kind: RayService
    path: spec/rayClusterConfig/headGroupSpec/template/spec/containers/image
  - kind: RayService
    path: spec/rayClusterConfig/workerGroupSpecs/template/spec/containers/image
