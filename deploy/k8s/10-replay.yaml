# The replay service: one replica with a persistent volume for its
# checkpoints (it restores the newest at start and writes one on SIGTERM).
apiVersion: v1
kind: Service
metadata:
  name: replay
  namespace: safepicking
  labels: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: replay}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: replay}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
    - {name: metrics, port: 9101, targetPort: metrics}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: replay
  namespace: safepicking
spec:
  serviceName: replay
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: replay}
  template:
    metadata:
      labels: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: replay}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9101"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 120
      securityContext: {runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: replay
          image: safepicking-runtime:latest
          imagePullPolicy: IfNotPresent
          args: [replay, serve, --experiment, /config/experiment.toml,
                 --listen, "0.0.0.0:50051", --metrics-listen, "0.0.0.0:9101",
                 --checkpoint-dir, /data/replay]
          env:
            - {name: SAFEPICKING_LOG_FORMAT, value: json}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9101}
          readinessProbe:
            exec: {command: [safepicking, probe, "http://127.0.0.1:9101/ready"]}
            periodSeconds: 10
          livenessProbe:
            exec: {command: [safepicking, probe, "http://127.0.0.1:9101/live"]}
            initialDelaySeconds: 120
            periodSeconds: 20
          resources:
            requests: {cpu: "1", memory: 8Gi}
            limits: {memory: 16Gi}
          volumeMounts:
            - {name: config, mountPath: /config, readOnly: true}
            - {name: replay-checkpoints, mountPath: /data/replay}
      volumes:
        - name: config
          configMap: {name: safepicking-experiment}
  volumeClaimTemplates:
    - metadata:
        name: replay-checkpoints
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 20Gi}
