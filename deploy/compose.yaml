# The service on one GPU, Prometheus scraping its /metrics, Grafana showing the dashboard.
#   docker compose -f deploy/compose.yaml up --build
# On a machine without a GPU add the CPU override:
#   docker compose -f deploy/compose.yaml -f deploy/compose.cpu.yaml up --build
name: plans

services:
  plans:
    build:
      context: ..
      dockerfile: Dockerfile
    image: plans:0.1.0
    init: true
    ports:
      - "8000:8000"
      - "8001:8001"  # gRPC (Open Inference Protocol); it listens where --host says, 0.0.0.0 in the image
    environment:
      PLANS_MODELS: wote,resworld
      PLANS_MAX_BATCH_SIZE: "32"
      PLANS_MAX_QUEUE_DELAY_MS: "2.0"
      # no value: passed on from the shell when set there (16+ characters), else unset (no auth)
      PLANS_API_TOKEN:
    stop_grace_period: 30s
    restart: unless-stopped
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  prometheus:
    image: prom/prometheus:v3.5.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.retention.time=7d
    ports:
      - "9090:9090"
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
    depends_on:
      - plans
    restart: unless-stopped

  grafana:
    image: grafana/grafana:12.2.0
    ports:
      - "3000:3000"
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/plans.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    depends_on:
      - prometheus
    restart: unless-stopped
