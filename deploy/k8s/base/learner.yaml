# The learners: `mqmt worker --role learner` takes jobs that have rollout
# hosts and runs each one's learner, which samples the shards the
# coordinator lists and broadcasts weights from port 50052 on the pod's
# IP. On SIGTERM the learner uploads a checkpoint before it goes; the job
# returns to the queue.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mqmt-learner
  labels:
    app.kubernetes.io/name: mqmt-learner
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: mqmt-learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mqmt-learner
      annotations:
        # Prometheus's usual pod discovery (see overlays/prometheus-operator
        # for a PodMonitor instead).
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsUser: 10001
        runAsNonRoot: true
      containers:
        - name: learner
          image: mqmt
          args:
            - worker
            - --role=learner
            - --work=/work
            - --learner-port=50052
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
            - name: weights
              containerPort: 50052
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
              cpu: "2"
              memory: 4Gi
            limits:
              memory: 8Gi
              # The GPU variant: an image built with candle's `cuda`
              # feature (and a CUDA base image), then
              # nvidia.com/gpu: 1
          volumeMounts:
            - name: work
              mountPath: /work
            - name: token
              mountPath: /secrets
              readOnly: true
      # GPU nodes are usually tainted:
      # tolerations:
      #   - key: nvidia.com/gpu
      #     operator: Exists
      #     effect: NoSchedule
      volumes:
        - name: work
          emptyDir: {}
        - name: token
          secret:
            secretName: mqmt-token
