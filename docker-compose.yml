# GPU server by default; `docker compose --profile cpu up omgs-cpu` for the CPU backends.
# API keys: set OMGS_API_KEYS (comma-separated) in the environment or an .env file; the server refuses to listen on a
# non-loopback address without them.
# Weights: the GPU service runs the paper path (MASt3R tracking, SAM masks, CLIP text queries) for each model found in
# ./weights, mounted read-only at /weights; a model that is not there keeps its CPU stand-in (classical frontend, graph
# segmenter, no text queries), named as a stand-in in the server log and in each session's "backends". The layout is
# the one `omgs weights` lists (OMGS_WEIGHTS_DIR=./weights omgs weights), e.g.
#   ./weights/MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth   (CC BY-NC-SA 4.0: non-commercial use only)
#   ./weights/sam-vit-huge/{config.json, preprocessor_config.json, model.safetensors}
#   ./weights/clip-vit-base-patch16/{config.json, model.safetensors, tokenizer files...}
# fetched with `OMGS_WEIGHTS_DIR=./weights omgs weights fetch mast3r` (and sam-vit-huge, clip-vit-b16). Another host
# folder: OMGS_WEIGHTS_HOST=/path/to/weights docker compose up.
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
      - ${OMGS_WEIGHTS_HOST:-./weights}:/weights:ro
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
