# `kubectl kustomize deploy/k8s` renders the base; overlays/ holds an
# example of adapting it to a cluster.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
bases:
  - base
