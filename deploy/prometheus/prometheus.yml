# Scrapes the service of deploy/compose.yaml; /metrics needs no token.
global:
  scrape_interval: 5s
  evaluation_interval: 15s

scrape_configs:
  - job_name: plans
    metrics_path: /metrics
    static_configs:
      - targets: ["plans:8000"]
