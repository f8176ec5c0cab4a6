# Grafana provisioning: loads deploy/grafana/*.json (mount that folder at
# /var/lib/grafana/dashboards).
apiVersion: 1
providers:
  - name: safepicking
    type: file
    options:
      path: /var/lib/grafana/dashboards
