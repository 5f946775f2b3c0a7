apiVersion: 1
providers:
  - name: plans
    folder: PLAN-S
    type: file
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
