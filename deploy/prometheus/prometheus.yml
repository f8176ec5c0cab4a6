# Prometheus for a SafePicking fleet (docker-compose.yml mounts this file;
# the Kubernetes manifests use pod annotations instead, see k8s/prometheus.yaml).
global:
  scrape_interval: 5s
  evaluation_interval: 5s

rule_files:
  - rules.yml   # relative to this file

scrape_configs:
  - job_name: replay
    static_configs:
      - targets: ["replay:9101"]
  - job_name: learner
    static_configs:
      - targets: ["learner:9100"]
  - job_name: evaluator
    static_configs:
      - targets: ["evaluator:9103"]
  - job_name: policy
    static_configs:
      - targets: ["policy:9102"]
  # Every actor replica: the service name resolves to all of their addresses.
  - job_name: actor
    dns_sd_configs:
      - names: ["actor"]
        type: A
        port: 9104
        refresh_interval: 5s
