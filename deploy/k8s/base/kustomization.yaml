# robocritic on Kubernetes: a KubeRay RayService runs the Serve app (policy, world model, critic, REST
# ingress); the orchestrator Deployment serves the robots' gRPC over the app's handles; Redis holds the
# sessions. Render with `kubectl kustomize deploy/k8s/overlays/cpu` (or overlays/gpu).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: robocritic
    includeSelectors: false
resources:
  - redis.yaml
  - secret.yaml
  - rayservice.yaml
  - orchestrator.yaml
configMapGenerator:
  - name: robocritic-settings
    files:
      - settings.yaml
configurations:
  - kustomizeconfig.yaml
images:
  - name: robocritic
    newName: robocritic
    newTag: cpu
