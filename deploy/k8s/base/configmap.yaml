# What every job starts from (`mqmt serve --job-defaults`; a job's own
# settings override it key by key), and where the workers find the
# coordinator.
apiVersion: v1
kind: ConfigMap
metadata:
  name: mqmt-config
data:
  MQMT_SERVER: http://mqmt-coordinator:50051
  job-defaults.toml: |
    # The keys of `mqmt train --config` (see the README).
    eval_every = 1000
    checkpoint_replay = 2000
    [adapt]
    steps = 100
