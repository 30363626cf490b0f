# Grafana datasource provisioning: the compose stack's Prometheus. The dashboard queries its "Data source"
# variable (type prometheus), which starts on the default datasource: this one (isDefault).
apiVersion: 1
datasources:
  - name: Prometheus
    uid: xsv-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 5s   # = scrape_interval, so $__rate_interval covers at least 4 scrapes
