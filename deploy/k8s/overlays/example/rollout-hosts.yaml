# Four rollout hosts.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: mqmt-rollout
spec:
  replicas: 4
