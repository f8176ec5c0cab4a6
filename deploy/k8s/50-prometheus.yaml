# Prometheus for the cluster fleet: scrapes every pod of the fleet (found
# through the headless Services' DNS) and evaluates deploy/prometheus/rules.yml (embedded below
# verbatim; the test suite checks that they are equal).
apiVersion: v1
kind: ServiceAccount
metadata:
  name: prometheus
  namespace: safepicking
---
apiVersion: rbac.authorization.k8s.io/v1
kind: Role
metadata:
  name: prometheus
  # Not needed for DNS discovery; kept so that a Prometheus with Kubernetes
  # discovery (role: pod) can use this account.
  namespace: safepicking
rules:
  - apiGroups: [""]
    resources: [pods, services, endpoints]
    verbs: [get, list, watch]
---
apiVersion: rbac.authorization.k8s.io/v1
kind: RoleBinding
metadata:
  name: prometheus
  namespace: safepicking
roleRef:
  apiGroup: rbac.authorization.k8s.io
  kind: Role
  name: prometheus
subjects:
  - kind: ServiceAccount
    name: prometheus
    namespace: safepicking
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: prometheus
  namespace: safepicking
data:
  prometheus.yml: |
    global:
      scrape_interval: 5s
      evaluation_interval: 5s
    rule_files:
      - rules.yml
    # DNS discovery (Debian's Prometheus build, the one in the image, has no
    # Kubernetes discovery): the headless Services give every pod's address.
    # The pods also carry prometheus.io/* annotations for a cluster-wide
    # Prometheus that has it.
    scrape_configs:
      - job_name: replay
        dns_sd_configs:
          - {names: [replay.safepicking.svc], type: A, port: 9101, refresh_interval: 15s}
      - job_name: learner
        dns_sd_configs:
          - {names: [learner.safepicking.svc], type: A, port: 9100, refresh_interval: 15s}
      - job_name: actor
        dns_sd_configs:
          - {names: [actor.safepicking.svc], type: A, port: 9104, refresh_interval: 15s}
      - job_name: evaluator
        dns_sd_configs:
          - {names: [evaluator.safepicking.svc], type: A, port: 9103, refresh_interval: 15s}
      - job_name: policy
        dns_sd_configs:
          - {names: [policy-pods.safepicking.svc], type: A, port: 9102, refresh_interval: 15s}
  rules.yml: |
    # Recording and alerting rules for a SafePicking fleet (promtool check rules;
    # rules_test.yml holds their unit tests: promtool test rules).
    groups:
      - name: safepicking.recording
        rules:
          - record: safepicking:env_steps:rate1m
            expr: sum(rate(safepicking_actor_env_steps_total[1m]))
          - record: safepicking:learner_updates:rate1m
            expr: sum(rate(safepicking_learner_iterations_total[1m]))
          - record: safepicking:replay_inserts:rate1m
            expr: sum(rate(safepicking_replay_inserts_total[1m]))
          - record: safepicking:replay_sample_wait:ratio1m
            # Seconds per second the learner's sample calls waited on the rate
            # limiter (1 = always waiting for actors).
            expr: sum(rate(safepicking_replay_sample_wait_seconds_total[1m]))
          - record: safepicking:actor_policy_lag:max
            expr: max(safepicking_actor_policy_lag_versions)

      - name: safepicking.alerts
        rules:
          - alert: SafePickingLearnerDown
            expr: up{job="learner"} == 0
            for: 1m
            labels:
              severity: critical
            annotations:
              summary: "The learner's metrics endpoint is not answering"
          - alert: SafePickingLearnerStalled
            # Actors are producing transitions but the learner's iteration does
            # not move.
            expr: |
              sum(rate(safepicking_learner_iterations_total[2m])) == 0
              and on() sum(rate(safepicking_replay_inserts_total[2m])) > 0
            for: 2m
            labels:
              severity: critical
            annotations:
              summary: "The learner has made no update in 2 minutes while actors insert"
          - alert: SafePickingReplayStarving
            # The learner waits on the rate limiter most of the time: too few
            # actors (or actors that stopped) for replay ratio 16.
            expr: sum(rate(safepicking_replay_sample_wait_seconds_total[2m])) > 0.8
            for: 5m
            labels:
              severity: warning
            annotations:
              summary: "The learner waits for transitions {{ $value | humanizePercentage }} of the time"
          - alert: SafePickingReplayNoInserts
            expr: sum(rate(safepicking_replay_inserts_total[2m])) == 0
            for: 2m
            labels:
              severity: critical
            annotations:
              summary: "No transition reached the replay service in 2 minutes"
          - alert: SafePickingPolicyLagHigh
            expr: max(safepicking_actor_policy_lag_versions) > 500
            for: 5m
            labels:
              severity: warning
            annotations:
              summary: "An actor acts with parameters {{ $value }} versions old"
---
apiVersion: v1
kind: Service
metadata:
  name: prometheus
  namespace: safepicking
spec:
  selector: {app.kubernetes.io/name: prometheus}
  ports:
    - {name: web, port: 9090, targetPort: web}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: prometheus
  namespace: safepicking
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/name: prometheus}
  template:
    metadata:
      labels: {app.kubernetes.io/name: prometheus}
    spec:
      serviceAccountName: prometheus
      securityContext: {runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: prometheus
          image: safepicking-prometheus:latest
          imagePullPolicy: IfNotPresent
          args: [--config.file=/etc/prometheus/prometheus.yml, --storage.tsdb.path=/prometheus,
                 --web.listen-address=0.0.0.0:9090]
          ports:
            - {name: web, containerPort: 9090}
          readinessProbe:
            httpGet: {path: /-/ready, port: web}
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 4Gi}
          volumeMounts:
            - {name: config, mountPath: /etc/prometheus, readOnly: true}
            - {name: data, mountPath: /prometheus}
      volumes:
        - name: config
          configMap: {name: prometheus}
        - name: data
          emptyDir: {}
