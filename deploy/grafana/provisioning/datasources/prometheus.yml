# Grafana provisioning: the fleet's Prometheus (compose service `prometheus`).
apiVersion: 1
datasources:
  - name: Prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
