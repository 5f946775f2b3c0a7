# Override for machines without a GPU: the CPU-only image, no GPU reservation.
#   docker compose -f deploy/compose.yaml -f deploy/compose.cpu.yaml up --build
services:
  plans:
    build:
      args:
        BASE_IMAGE: ubuntu:24.04
        PROVIDERS: CPUExecutionProvider
    image: plans:0.1.0-cpu
    environment:
      PLANS_PROVIDERS: CPUExecutionProvider
    deploy: !reset null
