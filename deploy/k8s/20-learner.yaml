# The learner: exactly one replica (Recreate: never two at once), its run
# directory (checkpoints, resumed at start) on a persistent volume. For a
# GPU, set SAFEPICKING_DEVICE to cuda and request nvidia.com/gpu: 1; that
# needs an image with libtorch's CUDA libraries (the image `make images`
# builds is CPU only).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: learner-run
  namespace: safepicking
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 5Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: learner
  namespace: safepicking
  labels: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: learner}
spec:
  selector: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: learner}
  ports:
    - {name: params, port: 50070, targetPort: params}
    - {name: metrics, port: 9100, targetPort: metrics}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: learner
  namespace: safepicking
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: learner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: safepicking, app.kubernetes.io/component: learner}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 120
      securityContext: {runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: learner
          image: safepicking-runtime:latest
          imagePullPolicy: IfNotPresent
          args: [learner]
          env:
            - {name: SAFEPICKING_CONFIG, value: /config/experiment.toml}
            - {name: SAFEPICKING_TRANSPORT, value: grpc}
            - {name: SAFEPICKING_RUN_DIR, value: /data/run}
            - {name: SAFEPICKING_REPLAY, value: "http://replay:50051"}
            - {name: SAFEPICKING_PARAMS_LISTEN, value: "0.0.0.0:50070"}
            - {name: SAFEPICKING_METRICS_LISTEN, value: "0.0.0.0:9100"}
            - {name: SAFEPICKING_DEVICE, value: cpu}
            - {name: SAFEPICKING_LOG_FORMAT, value: json}
            - {name: OMP_NUM_THREADS, value: "4"}
          ports:
            - {name: params, containerPort: 50070}
            - {name: metrics, containerPort: 9100}
          readinessProbe:
            exec: {command: [safepicking, probe, "http://127.0.0.1:9100/ready"]}
            periodSeconds: 10
          livenessProbe:
            exec: {command: [safepicking, probe, "http://127.0.0.1:9100/live"]}
            initialDelaySeconds: 120
            periodSeconds: 20
          resources:
            requests: {cpu: "4", memory: 8Gi}
            limits: {memory: 16Gi}
            # limits: {nvidia.com/gpu: 1}   # with a CUDA image and SAFEPICKING_DEVICE=cuda
          volumeMounts:
            - {name: config, mountPath: /config, readOnly: true}
            - {name: run, mountPath: /data/run}
      volumes:
        - name: config
          configMap: {name: safepicking-experiment}
        - name: run
          persistentVolumeClaim: {claimName: learner-run}
