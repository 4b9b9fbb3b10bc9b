# Optional: with the Prometheus operator (kube-prometheus-stack), scrape the run's pods the way
# deploy/prometheus/prometheus.yml does in compose: job "vgaifoso" for the coordinator's exporter on
# the head, job "ray" for every node's Ray metrics. The dashboards in deploy/grafana/ then work as
# they are (they filter on these job names and on the run/algo/env labels only).
apiVersion: monitoring.coreos.com/v1
kind: PodMonitor
metadata:
  name: vgaifoso
  labels:
    app.kubernetes.io/name: vgaifoso
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: vgaifoso
  podMetricsEndpoints:
    - port: vgaifoso-metrics
      interval: 15s
      relabelings:
        - {action: replace, targetLabel: job, replacement: vgaifoso}
    - port: metrics
      interval: 15s
      relabelings:
        - {action: replace, targetLabel: job, replacement: ray}
