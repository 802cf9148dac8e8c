# An example deployment: its own namespace, a pinned image, four rollout
# hosts, and a token of its own:
#
#   kubectl apply -k deploy/k8s/overlays/example
#
# (Written with the fields every kustomize since v2.0 reads, Debian's
# kubectl included; newer ones warn that `bases` and
# `patchesStrategicMerge` have successors.)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: mqmt
bases:
  - ../../base
resources:
  - namespace.yaml
images:
  - name: ghcr.io/mqmt/mqmt
    newName: registry.example.com/robotics/mqmt
    newTag: 0.1.0
patchesStrategicMerge:
  - rollout-hosts.yaml
secretGenerator:
  - name: mqmt-token
    behavior: replace
    literals:
      - token=replace-with-a-long-random-string
