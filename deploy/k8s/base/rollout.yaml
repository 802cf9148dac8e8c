# The rollout hosts: one pod per host (the unit of scale, since iceoryx2
# reaches only processes on one host). Each pod holds one replay container
# (`mqmt worker --role rollout`: the host's replay shard, on port 50061 of
# the pod's IP) and actor containers (`mqmt actor --follow`), sharing a
# memory-backed /dev/shm and the iceoryx2 root for zero-copy transport,
# and /run/mqmt for the job's files and the actors' slots. On SIGTERM the
# actors flush their last batch and the host leaves its job, which goes on
# with the other hosts.
apiVersion: v1
kind: Service
metadata:
  name: mqmt-rollout
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: mqmt-rollout
  ports:
    - name: replay
      port: 50061
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: mqmt-rollout
  labels:
    app.kubernetes.io/name: mqmt-rollout
spec:
  serviceName: mqmt-rollout
  replicas: 2
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app.kubernetes.io/name: mqmt-rollout
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mqmt-rollout
      annotations:
        # Prometheus's usual pod discovery (see overlays/prometheus-operator
        # for a PodMonitor instead).
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 30
      # One process namespace for the pod: the shard and its actors are
      # one iceoryx2 deployment, which tells a live process from a dead
      # one across all of them.
      shareProcessNamespace: true
      securityContext:
        runAsUser: 10001
        runAsNonRoot: true
        fsGroup: 10001
      containers:
        - name: replay
          image: mqmt
          args:
            - worker
            - --role=rollout
            - --work=/run/mqmt/work
            - --external-actors=/run/mqmt/slots
            - --actors=2
            - --shard-port=50061
            - --token-file=/secrets/token
            - --health-listen=0.0.0.0:8081
            - --metrics-listen=0.0.0.0:9090
          env:
            - name: MQMT_SERVER
              valueFrom:
                configMapKeyRef:
                  name: mqmt-config
                  key: MQMT_SERVER
            - name: MQMT_ADVERTISE
              valueFrom:
                fieldRef:
                  fieldPath: status.podIP
            - name: MQMT_HOST
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
          ports:
            - name: replay
              containerPort: 50061
            - name: health
              containerPort: 8081
            - name: metrics
              containerPort: 9090
          readinessProbe:
            grpc:
              port: 8081
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 8081
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              memory: 4Gi
          volumeMounts: &shared
            - name: shm
              mountPath: /dev/shm
            - name: iceoryx2
              mountPath: /tmp/iceoryx2
            - name: run
              mountPath: /run/mqmt
            - name: token
              mountPath: /secrets
              readOnly: true
        - name: actor-0
          image: mqmt
          args: [actor, --follow=/run/mqmt/slots, --slot=0, --token-file=/secrets/token]
          resources:
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              memory: 2Gi
          volumeMounts: *shared
        - name: actor-1
          image: mqmt
          args: [actor, --follow=/run/mqmt/slots, --slot=1, --token-file=/secrets/token]
          resources:
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              memory: 2Gi
          volumeMounts: *shared
      volumes:
        - name: shm
          emptyDir:
            medium: Memory
            sizeLimit: 1Gi
        - name: iceoryx2
          emptyDir:
            medium: Memory
            sizeLimit: 64Mi
        - name: run
          emptyDir: {}
        - name: token
          secret:
            secretName: mqmt-token
