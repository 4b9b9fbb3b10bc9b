# The one datasource the dashboards use. Its uid is what every panel names (deploy/grafana/build_dashboards.py,
# DATASOURCE_UID), so renaming it in the UI cannot break a panel; it is not editable there anyway.
apiVersion: 1

datasources:
  - name: Prometheus
    uid: vgaifoso-prometheus
    type: prometheus
    access: proxy
    # the prometheus service of docker-compose.yml, on the compose network
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      # the scrape interval of deploy/prometheus/prometheus.yml: Grafana sizes $__rate_interval from it
      timeInterval: 15s
      httpMethod: POST
