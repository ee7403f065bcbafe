# GPU server by default; `docker compose --profile cpu up omgs-cpu` for the CPU backends.
# API keys: set OMGS_API_KEYS (comma-separated) in the environment or an .env file; the server refuses to listen on a
# non-loopback address without them. Weights: put them in ./weights (see `omgs weights`); they are mounted read-only.
services:
  omgs:
    build:
      context: .
      target: gpu
    image: omgs:gpu
    ports:
      - "8000:8000"
    environment:
      OMGS_API_KEYS: ${OMGS_API_KEYS:?set OMGS_API_KEYS}
      OMGS_WEIGHTS_DIR: /weights
    volumes:
      - ./weights:/weights:ro
      - omgs-data:/data
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/healthz"]
      interval: 30s
      timeout: 5s
      start_period: 60s
      retries: 3
    restart: unless-stopped

  omgs-cpu:
    profiles: ["cpu"]
    build:
      context: .
      target: cpu
    image: omgs:cpu
    ports:
      - "8000:8000"
    environment:
      OMGS_API_KEYS: ${OMGS_API_KEYS:?set OMGS_API_KEYS}
      OMGS_WEIGHTS_DIR: /weights
    volumes:
      - ./weights:/weights:ro
      - omgs-data:/data
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/healthz"]
      interval: 30s
      timeout: 5s
      start_period: 20s
      retries: 3
    restart: unless-stopped

volumes:
  omgs-data:
