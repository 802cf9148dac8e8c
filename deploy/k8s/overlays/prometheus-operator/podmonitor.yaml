# Every mqmt pod's /metrics: the coordinator's series (jobs by state,
# workers), and each worker's with its roles' merged in (learner updates,
# batches waited for, weight versions and broadcast latency; each shard's
# transitions in, ring occupancy, batches served, duplicates and gaps; each
# actor's env steps and back-pressure; restarts by role). Series carry
# job_id, role, worker and actor labels; with honorLabels they win over a
# target label of the same name (the operator still adds namespace, pod
# and container).
apiVersion: monitoring.coreos.com/v1
kind: PodMonitor
metadata:
  name: mqmt
  labels:
    app.kubernetes.io/part-of: mqmt
spec:
  selector:
    matchExpressions:
      - key: app.kubernetes.io/name
        operator: In
        values: [mqmt-coordinator, mqmt-learner, mqmt-rollout]
  podMetricsEndpoints:
    - port: metrics
      path: /metrics
      interval: 15s
      honorLabels: true
