# Grafana provisioning: the Prometheus of docker-compose.yml as the default data source.
# The dashboards (config/grafana/dashboards) pick a Prometheus data source through their
# `datasource` variable; this one is the default, with a fixed uid.
apiVersion: 1

datasources:
  - name: Prometheus
    uid: armada-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      # the shipped scrape_interval (config/prometheus/prometheus.yml): $__rate_interval
      # then spans at least four scrapes
      timeInterval: 15s
      httpMethod: POST
