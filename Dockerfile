# The PLAN-S inference service: the shipped weights exported to ONNX at build time, served by
# `plans-serve` on ONNX Runtime. deploy/README.md has the commands; in short:
#   GPU (CUDA 13, cuDNN 9):  docker build -t plans .
#   CPU only:                docker build -t plans:cpu --build-arg BASE_IMAGE=ubuntu:24.04 \
#                                --build-arg PROVIDERS=CPUExecutionProvider .
# No `# syntax=` line: BuildKit would fetch that frontend from Docker Hub, and an offline build could not.
# BASE_IMAGE may be any apt-based image whose python3 is 3.11 or newer (debian:bookworm, ubuntu:24.04, ...).
ARG BASE_IMAGE=nvidia/cuda:13.0.2-cudnn-runtime-ubuntu24.04

# ---- base: the base image's Python in a virtual environment, shared by both stages below
FROM ${BASE_IMAGE} AS base
ENV DEBIAN_FRONTEND=noninteractive \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH
# Ubuntu's archive keeps only the newest build of each package, so a pinned apt version breaks
# the build at the next security update; the base image tag fixes the release instead.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -m venv "$VIRTUAL_ENV"

# ---- export: `pip install '.[train]'` (torch's CPU build: no GPU is needed to export) writes models/<preset>/<graph>.onnx
FROM base AS export
# Only this stage has torch (the runtime has none). TORCH_INDEX: an extra index with torch's CPU build, which PyPI
# does not carry; empty (--build-arg TORCH_INDEX=) takes torch from PIP_INDEX_URL alone: PyPI's build pulls CUDA
# libraries (GBs more); a mirror given as PIP_INDEX_URL must serve torch and every dependency of the project.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG PIP_INDEX_URL=https://pypi.org/simple
WORKDIR /src
# the project's own metadata first, then its sources: a change to model/ or export/ does not reinstall the
# dependencies. The pin torch==2.13.0 matches TORCH_INDEX's 2.13.0+cpu too, which pip prefers (a local version)
COPY pyproject.toml README.md ./
RUN PIP_EXTRA_INDEX_URL="$TORCH_INDEX" pip install "./[train]"
COPY model/ model/
COPY export/ export/
RUN pip install --no-deps --force-reinstall .
COPY weights/ weights/
RUN plans-export --weights-dir weights --out models

# ---- runtime: `pip install .`, the service and the dependencies pyproject.toml gives it: no extra, no torch
FROM base AS runtime
ARG PROVIDERS=CUDAExecutionProvider,CPUExecutionProvider
ARG PIP_INDEX_URL=https://pypi.org/simple
WORKDIR /opt/plans
COPY pyproject.toml README.md /tmp/src/
RUN pip install /tmp/src
COPY service/ /tmp/src/service/
# the service reads the contract, checks graph files against the manifest and shares the CLI help (no torch)
COPY model/__init__.py model/contract.py model/manifest.py model/cli.py /tmp/src/model/
RUN pip install --no-deps --force-reinstall /tmp/src && rm -rf /tmp/src \
    && useradd --system --uid 10001 --user-group --no-create-home --shell /usr/sbin/nologin plans
COPY --from=export /src/models/ /opt/plans/models/
# HOME: the user has none, and ONNX Runtime warns at startup for each session option reading it; /tmp exists in
# every base and is the writable volume under Kubernetes' read-only root file system (deploy/k8s)
ENV PLANS_MODEL_DIR=/opt/plans/models \
    PLANS_MODELS=wote,resworld \
    PLANS_PROVIDERS=${PROVIDERS} \
    HOME=/tmp
USER 10001:10001
# 8000: HTTP (v1, V2, metrics); 8001: the Open Inference Protocol over gRPC (PLANS_GRPC_PORT, as Triton)
EXPOSE 8000 8001
HEALTHCHECK --interval=15s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/v2/health/ready', timeout=4)"]
# on SIGTERM plans-serve stops listening, answers every request begun, then shuts the engines down (exit 0)
STOPSIGNAL SIGTERM
# anything else in the image (a shell, python3): docker run --entrypoint sh ... (deploy/README.md)
ENTRYPOINT ["plans-serve"]
CMD ["--host", "0.0.0.0", "--port", "8000"]
