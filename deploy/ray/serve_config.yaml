# Ray Serve config for a cluster:  serve deploy deploy/ray/serve_config.yaml
# Every node needs this checkout (deploy/ is not installed), `pip install '.[ray]'`, and the graphs at model_dir.
proxy_location: EveryNode
http_options:
  host: 0.0.0.0
  port: 8000
applications:
  - name: plans
    route_prefix: /
    import_path: deploy.ray.serve_app:build
    args:
      model_dir: /opt/plans/models
      models: wote,resworld
      providers: CUDAExecutionProvider,CPUExecutionProvider
      max_batch_size: "32"
    deployments:
      - name: plans
        max_ongoing_requests: 64
        autoscaling_config:
          min_replicas: 1
          max_replicas: 8
          target_ongoing_requests: 16
        ray_actor_options:
          num_cpus: 1
          num_gpus: 1
