"""Server settings: environment variables ``OMGS_*`` (pydantic-settings), overridden by the command line."""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class ServerSettings(BaseSettings):
    """Every limit and knob of the server. Environment: ``OMGS_<NAME>`` (e.g. ``OMGS_MAX_SESSIONS=4``)."""

    model_config = SettingsConfigDict(env_prefix="OMGS_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    device: Literal["cpu", "cuda", "auto"] = "cpu"
    data_dir: Path = Path("omgs-data")
    api_keys: str = Field("", description="comma-separated Bearer keys; empty: one is generated (and kept in "
                          "DATA_DIR/api_key)")
    api_keys_file: Path | None = Field(None, description="a file of Bearer keys, one a line ('#' starts a comment), "
                                       "re-read when its mtime changes (no restart): removing a line revokes the key")
    auth_disabled: bool = Field(False, description="no auth at all: refused unless the host is a loopback address")
    engine_config: Path | None = Field(None, description="YAML engine config all sessions start from")

    max_sessions: int = Field(8, ge=1)
    upload_window: int = Field(8, ge=1, le=1024, description="upload mode: frames in flight per stream")
    max_fps: float = Field(60.0, gt=0, description="live: faster frames are skipped; upload: reading is paced")
    max_message_bytes: int = Field(8 << 20, ge=1024, description="larger WebSocket messages get an error answer")
    hard_message_bytes: int = Field(64 << 20, ge=1024, description="larger WebSocket messages close the socket (1009)")
    max_image_bytes: int = Field(6 << 20, ge=1024)
    max_image_side: int = Field(4096, ge=16)
    max_image_pixels: int = Field(4096 * 3072, ge=256)
    max_render_side: int = Field(2048, ge=16)
    max_render_pixels: int = Field(2048 * 2048, ge=256)
    max_body_bytes: int = Field(1 << 20, ge=1024, description="REST request bodies over this get 413")
    max_query_chars: int = Field(200, ge=1)
    max_outbox: int = Field(256, ge=8, description="answers waiting to be sent on one stream; past it the client is "
                            "too slow and the stream is closed 4429 (client_too_slow)")
    send_timeout: float = Field(30.0, gt=0, description="a stream whose next answer cannot be sent for this long "
                                "(the client reads nothing) is closed 4429")
    key_max_sessions: int = Field(0, ge=0, description="sessions one API key may hold (0: only OMGS_MAX_SESSIONS); "
                                  "more -> 429 key_session_limit")
    key_max_bytes: int = Field(0, ge=0, description="bytes one API key's sessions may store on disk (0: no limit); "
                               "reached -> new sessions 403 and new frames error key_storage_limit")
    key_max_fps: float = Field(0.0, ge=0, description="frames per second one API key may stream over all its "
                               "sessions (0: no limit); live: over it -> skipped/rate_limit, upload: reads paced")
    live_first_wait_s: float = Field(1.0, ge=0, description="an upload session's frame waits while a live "
                                     "session's frame is being tracked, at most this long, and while live sessions "
                                     "stream one upload frame is tracked at a time (live frames are skipped when "
                                     "late, upload clients wait anyway); 0: no priority")
    checkpoint_every: int = Field(100, ge=1, description="engine checkpoint every N pushed frames (and at "
                                  "finalize / end of stream)")
    fsync: bool = Field(True, description="fsync the frame log and SQLite on every answer (power-loss safe); "
                        "without it a process crash still loses nothing acknowledged")

    engine: Literal["local", "ray"] = Field("local", description="where each session's engine runs: in this "
                                            "process, or in a Ray actor on a cluster (docs/ray.md)")
    ray_address: str | None = Field(None, description="engine ray: 'auto' (the cluster this machine joined), "
                                    "HOST:PORT of the head's GCS, or none (a one-node Ray instance of its own)")
    ray_num_cpus: float = Field(1.0, ge=0, description="engine ray: CPUs each session's actor asks for")
    ray_num_gpus: float | None = Field(None, ge=0, description="engine ray: GPUs each session's actor asks for; "
                                       "none: 1 when the engine needs CUDA (device cuda, gsplat renderer), else 0")
    ray_start_timeout: float = Field(120.0, gt=0, description="engine ray: seconds for an actor to start (place, "
                                     "import, restore) before the session creation or restore fails")

    def key_list(self) -> list[str]:
        return [k.strip() for k in self.api_keys.split(",") if k.strip()]


def is_loopback(host: str) -> bool:
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
