# CPU cluster: the embedded default's models (bundled Diffusion Policy, simulator world model, compact
# critic) as Serve deployments on CPU worker pods.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: robocritic
resources:
  - ../../base
  - namespace.yaml
images:
  - name: robocritic
    newName: robocritic
    newTag: cpu
