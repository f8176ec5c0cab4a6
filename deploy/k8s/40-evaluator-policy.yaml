# The evaluation actor (learning curve, safepicking_eval_* metrics) and the
# policy server following the learner (Act / Plan / Info on port 50061).
apiVersion: v1
kind: Service
metadata:
  name: evaluator
  namespace: safepicking
  labels: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: evaluator}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: evaluator}
  ports:
    - {name: metrics, port: 9103, targetPort: metrics}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: evaluator
  namespace: safepicking
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: evaluator}
  template:
    metadata:
      labels: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: evaluator}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9103"
        prometheus.io/path: /metrics
    spec:
      securityContext: {runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: evaluator
          image: safepicking-runtime:latest
          imagePullPolicy: IfNotPresent
          args: [evaluator]
          env:
            - {name: SAFEPICKING_CONFIG, value: /config/experiment.toml}
            - {name: SAFEPICKING_RUN_DIR, value: /data/run}
            - {name: SAFEPICKING_PARAMS, value: "http://learner:50070"}
            - {name: SAFEPICKING_EVAL_METRICS_LISTEN, value: "0.0.0.0:9103"}
            - {name: SAFEPICKING_LOG_FORMAT, value: json}
          ports:
            - {name: metrics, containerPort: 9103}
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {memory: 2Gi}
          volumeMounts:
            - {name: config, mountPath: /config, readOnly: true}
            - {name: scratch, mountPath: /data}
      volumes:
        - name: config
          configMap: {name: safepicking-experiment}
        - name: scratch
          emptyDir: {}
---
apiVersion: v1
kind: Service
metadata:
  name: policy
  namespace: safepicking
  labels: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: policy}
spec:
  selector: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: policy}
  ports:
    - {name: grpc, port: 50061, targetPort: grpc}
    - {name: metrics, port: 9102, targetPort: metrics}
---
# Headless twin of `policy` for Prometheus (one address per replica).
apiVersion: v1
kind: Service
metadata:
  name: policy-pods
  namespace: safepicking
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: policy}
  ports:
    - {name: metrics, port: 9102, targetPort: metrics}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: policy
  namespace: safepicking
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: policy}
  template:
    metadata:
      labels: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: policy}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9102"
        prometheus.io/path: /metrics
    spec:
      securityContext: {runAsUser: 10001, runAsGroup: 10001}
      containers:
        - name: policy
          image: safepicking-runtime:latest
          imagePullPolicy: IfNotPresent
          args: [serve, --follow, "http://learner:50070", --listen, "0.0.0.0:50061",
                 --metrics-listen, "0.0.0.0:9102"]
          ports:
            - {name: grpc, containerPort: 50061}
            - {name: metrics, containerPort: 9102}
          readinessProbe:
            exec: {command: [safepicking, probe, "http://127.0.0.1:9102/ready"]}
            periodSeconds: 10
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {memory: 2Gi}
