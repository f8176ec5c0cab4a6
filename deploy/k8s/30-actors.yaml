# The actors: as many replicas as the budget allows (kubectl scale
# deployment/actor --replicas=N). Each takes its id from its pod name
# (--id auto) and sends over gRPC; a restarted actor starts new episodes.
apiVersion: v1
kind: Service
metadata:
  name: actor
  namespace: safepicking
  labels: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: actor}
spec:
  clusterIP: None   # headless: DNS gives every actor's address (Prometheus)
  selector: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: actor}
  ports:
    - {name: metrics, port: 9104, targetPort: metrics}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
  namespace: safepicking
spec:
  replicas: 4
  selector:
    matchLabels: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: actor}
  template:
    metadata:
      labels: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: actor}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9104"
        prometheus.io/path: /metrics
    spec:
      securityContext: {runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: actor
          image: safepicking-runtime:latest
          imagePullPolicy: IfNotPresent
          args: [actor, --id, auto]
          env:
            - {name: SAFEPICKING_CONFIG, value: /config/experiment.toml}
            - {name: SAFEPICKING_TRANSPORT, value: grpc}
            - {name: SAFEPICKING_REPLAY, value: "http://replay:50051"}
            - {name: SAFEPICKING_PARAMS, value: "http://learner:50070"}
            - {name: SAFEPICKING_ACTOR_METRICS_LISTEN, value: "0.0.0.0:9104"}
            - {name: SAFEPICKING_LOG_FORMAT, value: json}
          ports:
            - {name: metrics, containerPort: 9104}
          livenessProbe:
            exec: {command: [safepicking, probe, "http://127.0.0.1:9104/live"]}
            initialDelaySeconds: 120
            periodSeconds: 20
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {memory: 2Gi}
          volumeMounts:
            - {name: config, mountPath: /config, readOnly: true}
            - {name: piles, mountPath: /data/.cache}
      volumes:
        - name: config
          configMap: {name: safepicking-experiment}
        - name: piles
          emptyDir: {}
