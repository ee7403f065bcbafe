# A Ray cluster on one host: the head (Ray head + the omgs front, no engines: --num-cpus=0) and workers that host
# the sessions' engines. Kept correct by reading (like ../../Dockerfile); docs/ray.md walks through it.
#   docker build --target cpu -t omgs:cpu ../.. && docker compose build
#   RAY_AUTH_TOKEN=$(python -c "import secrets; print(secrets.token_hex(32))") OMGS_API_KEYS=... \
#     docker compose up --scale ray-worker=2
# Kill a worker (`docker kill ray-ray-worker-1`): its sessions say `restoring`, move to the other worker
# (from the last checkpoint plus the frame log, kept by the front in the omgs-data volume) and carry on.
x-ray-env: &ray-env
  RAY_AUTH_MODE: token  # every node of the cluster must hold the same token
  RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN (the same secret on every node)}

services:
  ray-head:
    build: .
    image: omgs-ray:cpu
    environment:
      <<: *ray-env
      OMGS_API_KEYS: ${OMGS_API_KEYS:?set OMGS_API_KEYS}
      OMGS_ENGINE: ray
      OMGS_RAY_ADDRESS: auto  # the head this container starts
      OMGS_RAY_NUM_CPUS: "1"  # CPUs each session's engine asks for (CPU default backends)
      OMGS_DEVICE: ${OMGS_DEVICE:-cpu}  # cuda: each engine asks Ray for one GPU (the front needs none)
      OMGS_WEIGHTS_DIR: /weights
    command: >-
      sh -c "ray start --head --port=6379 --num-cpus=0 --include-dashboard=false --disable-usage-stats &&
      exec omgs-server --host 0.0.0.0 --port 8000 --data-dir /data"
    ports:
      - "8000:8000"
    volumes:
      - omgs-data:/data  # the frame logs and checkpoints: only the front writes them
      - ./weights:/weights:ro
    shm_size: 2gb  # Ray's object store lives in /dev/shm
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/healthz"]
      interval: 30s
      timeout: 5s
      start_period: 60s
      retries: 3
    restart: unless-stopped

  ray-worker:
    image: omgs-ray:cpu
    depends_on: [ray-head]
    environment:
      <<: *ray-env
      OMGS_WEIGHTS_DIR: /weights
    command: ray start --address=ray-head:6379 --num-cpus=2 --disable-usage-stats --block
    volumes:
      - ./weights:/weights:ro  # engines load their weights on the worker
    shm_size: 2gb
    restart: unless-stopped

  # GPU workers: build omgs-ray:gpu (./Dockerfile), then `OMGS_DEVICE=cuda docker compose --profile gpu up
  # --scale ray-worker=0`: every engine then asks for one GPU and lands on a GPU worker.
  ray-gpu-worker:
    profiles: ["gpu"]
    image: omgs-ray:gpu
    depends_on: [ray-head]
    environment:
      <<: *ray-env
      OMGS_WEIGHTS_DIR: /weights
    command: ray start --address=ray-head:6379 --num-gpus=1 --disable-usage-stats --block
    volumes:
      - ./weights:/weights:ro
    shm_size: 4gb
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    restart: unless-stopped

volumes:
  omgs-data:
