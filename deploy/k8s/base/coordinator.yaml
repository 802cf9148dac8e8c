# The coordinator: jobs in SQLite and checkpoints as files, on a volume
# claim. One replica (SQLite has one writer); Recreate, so an old pod lets
# go of the volume before a new one opens it. On SIGTERM it stops taking
# calls; a restart requeues the jobs that were running.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: mqmt-data
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 20Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mqmt-coordinator
  labels:
    app.kubernetes.io/name: mqmt-coordinator
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: mqmt-coordinator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mqmt-coordinator
      annotations:
        # Prometheus's usual pod discovery (see overlays/prometheus-operator
        # for a PodMonitor instead).
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsUser: 10001
        runAsNonRoot: true
        fsGroup: 10001
      containers:
        - name: coordinator
          image: mqmt
          args:
            - serve
            - --listen=0.0.0.0:50051
            - --data=/data
            - --local-workers=0
            - --token-file=/secrets/token
            - --job-defaults=/config/job-defaults.toml
            - --health-listen=0.0.0.0:8081
            - --metrics-listen=0.0.0.0:9090
          ports:
            - name: grpc
              containerPort: 50051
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
              cpu: 500m
              memory: 512Mi
            limits:
              memory: 2Gi
          volumeMounts:
            - name: data
              mountPath: /data
            - name: token
              mountPath: /secrets
              readOnly: true
            - name: config
              mountPath: /config
              readOnly: true
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: mqmt-data
        - name: token
          secret:
            secretName: mqmt-token
        - name: config
          configMap:
            name: mqmt-config
            items:
              - key: job-defaults.toml
                path: job-defaults.toml
---
apiVersion: v1
kind: Service
metadata:
  name: mqmt-coordinator
spec:
  selector:
    app.kubernetes.io/name: mqmt-coordinator
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
