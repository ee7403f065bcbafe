# omgs server image. Two targets:
#   docker build --target cpu -t omgs:cpu .   CPU backends only (the embedded default)
#   docker build --target gpu -t omgs:gpu .   CUDA torch + gsplat (the paper path; needs the NVIDIA runtime)
# Model weights are never baked in: mount a host folder at /weights (see `omgs weights`).

FROM python:3.11-slim AS base
ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1 OMGS_WEIGHTS_DIR=/weights OMGS_DATA_DIR=/data
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 curl \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/omgs
COPY pyproject.toml README.md ./
COPY omgs_engine ./omgs_engine
COPY server ./server
COPY client ./client

FROM base AS cpu
# torch from the default index; point pip at a CPU-only torch index to make the image smaller
RUN pip install "torch==2.13.0" && pip install ".[server]"
EXPOSE 8000
VOLUME ["/data", "/weights"]
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s CMD curl -fsS http://127.0.0.1:8000/healthz || exit 1
CMD ["omgs-server", "--host", "0.0.0.0", "--port", "8000", "--device", "cpu", "--data-dir", "/data"]

FROM nvidia/cuda:12.4.1-cudnn-devel-ubuntu22.04 AS gpu
ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1 OMGS_WEIGHTS_DIR=/weights OMGS_DATA_DIR=/data \
    TORCH_CUDA_ARCH_LIST="8.0;8.6;8.9;9.0"
RUN apt-get update && apt-get install -y --no-install-recommends python3.11 python3.11-venv python3-pip \
    libgl1 libglib2.0-0 curl git && rm -rf /var/lib/apt/lists/* \
    && python3.11 -m venv /venv
ENV PATH=/venv/bin:$PATH
WORKDIR /opt/omgs
COPY pyproject.toml README.md ./
COPY omgs_engine ./omgs_engine
COPY server ./server
COPY client ./client
RUN pip install "torch==2.13.0" && pip install ".[server,gpu]"
EXPOSE 8000
VOLUME ["/data", "/weights"]
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s CMD curl -fsS http://127.0.0.1:8000/healthz || exit 1
CMD ["omgs-server", "--host", "0.0.0.0", "--port", "8000", "--device", "cuda", "--data-dir", "/data"]
