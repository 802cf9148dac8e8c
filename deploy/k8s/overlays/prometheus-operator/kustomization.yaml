# For a cluster whose Prometheus is run by the Prometheus Operator (it
# reads PodMonitors, not the prometheus.io/* annotations the base sets):
#
#   kubectl apply -k deploy/k8s/overlays/prometheus-operator
#
# The base, plus one PodMonitor that scrapes the `metrics` port (9090,
# `--metrics-listen`) of the coordinator, learner and rollout pods. Needs
# the operator's CRDs (monitoring.coreos.com/v1) in the cluster.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
bases:
  - ../../base
resources:
  - podmonitor.yaml
