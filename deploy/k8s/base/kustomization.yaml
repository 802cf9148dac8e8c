# The mqmt service on Kubernetes, as a kustomize base:
#
#   kubectl apply -k deploy/k8s                    # this base, as it is
#   kubectl apply -k deploy/k8s/overlays/example   # a namespace, an image, 4 hosts
#
# - coordinator: one pod (jobs.sqlite and checkpoints on a volume claim);
# - learner: `mqmt worker --role learner`, the learners of jobs;
# - rollout: a StatefulSet, one pod per rollout host, each a replay
#   container and actor containers sharing /dev/shm and the iceoryx2 root.
# A job asks for its rollout hosts with `mqmt submit --rollout-hosts N`.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - configmap.yaml
  - secret.yaml
  - coordinator.yaml
  - learner.yaml
  - rollout.yaml
images:
  - name: mqmt
    newName: ghcr.io/mqmt/mqmt
    newTag: 0.1.0
