# omgs server image. Two targets:
#   docker build --target cpu -t omgs:cpu .   CPU backends only (the embedded default)
#   docker build --target gpu -t omgs:gpu .   CUDA torch + gsplat (the paper path; needs the NVIDIA runtime), engine
#                                             config configs/gpu.yaml + the paper models mounted at /weights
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
COPY configs ./configs
COPY scripts/gpu_engine_config.py ./scripts/
RUN pip install "torch==2.13.0" && pip install ".[server,gpu]"
# gsplat from PyPI compiles its CUDA kernels on first import: do it now, for TORCH_CUDA_ARCH_LIST, so no request
# waits minutes for it. torch refuses an nvcc of another CUDA major version than its own: if this step says so, change
# the base image's tag to torch's CUDA (`python -c "import torch; print(torch.version.cuda)"`).
RUN python -c "import torch; print('torch', torch.__version__, 'CUDA', torch.version.cuda)" \
    && python -c "from gsplat.cuda._backend import _C; assert _C is not None, 'gsplat: no CUDA toolkit'"
EXPOSE 8000
VOLUME ["/data", "/weights"]
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s CMD curl -fsS http://127.0.0.1:8000/healthz || exit 1
# The engine config: configs/gpu.yaml (gsplat on CUDA) plus each paper model mounted in /weights (MASt3R, SAM, CLIP);
# a model that is not mounted keeps its CPU stand-in, named as such in the log and in each session's "backends".
ENV OMGS_ENGINE_CONFIG=/tmp/omgs-engine.yaml
CMD ["sh", "-c", "python /opt/omgs/scripts/gpu_engine_config.py --out \"$OMGS_ENGINE_CONFIG\" && exec omgs-server --host 0.0.0.0 --port 8000 --device cuda --data-dir /data"]
