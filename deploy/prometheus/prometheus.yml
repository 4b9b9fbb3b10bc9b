# Prometheus for `docker compose up`: the service names below are those of docker-compose.yml and
# resolve on the compose network only. `promtool check config deploy/prometheus/prometheus.yml`
# validates this file (tests/deploy/test_prometheus.py runs it).
global:
  # Grafana's datasource sets timeInterval to the same value, so $__rate_interval spans >= 4 scrapes.
  scrape_interval: 15s
  scrape_timeout: 10s
  evaluation_interval: 15s
  external_labels:
    deployment: compose

scrape_configs:
  # The coordinator's exporter (services/metrics.py). It lives in the job's driver, which `ray job
  # submit` runs on the head node, bound to the head's compose-network address, ray-head:9400 (the
  # port is not published on the host). It answers while a training job runs; `up` is 0 between jobs.
  - job_name: vgaifoso
    static_configs:
      - targets: ["ray-head:9400"]
        labels:
          node: head

  # Ray's own metrics (`ray start --metrics-export-port=8080` on every node). The head has one fixed
  # name; the workers are scaled with `--scale ray-worker=N`, and Docker's DNS answers the service
  # name with one A record per container, so DNS discovery finds however many there are.
  - job_name: ray
    static_configs:
      - targets: ["ray-head:8080"]
        labels:
          node: head
    dns_sd_configs:
      - names: ["ray-worker"]
        type: A
        port: 8080
        refresh_interval: 30s
    relabel_configs:
      - source_labels: [__meta_dns_name]
        regex: (.+)
        target_label: node
        replacement: worker

  # Redis memory and command rates, through the redis-exporter service (Redis itself speaks no HTTP).
  - job_name: redis
    static_configs:
      - targets: ["redis-exporter:9121"]

  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
