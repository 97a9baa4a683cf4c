"""Settings from MPC_STUDIO_* environment variables (one class, defaults in one place)."""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

LOOPBACK_NAMES = {"localhost", "127.0.0.1", "::1"}


def is_loopback(host: str) -> bool:
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Settings(BaseSettings):
    """MPC Studio's server settings; each field is MPC_STUDIO_<NAME> in the environment."""

    model_config = SettingsConfigDict(env_prefix="MPC_STUDIO_", extra="ignore")

    data_dir: Path = Field(Path("data"), description="Where the SQLite file and recordings live.")
    database_url: str = Field("", description="SQLAlchemy URL; default sqlite:///<data_dir>/mpc_studio.db.")
    executor: str = Field("local", pattern="^(local|ray)$")
    ray_address: str = "auto"
    ray_store: str = Field(
        "auto",
        pattern="^(auto|direct|api)$",
        description="Who writes a Ray job's samples to the store: 'direct' (the Ray workers, which must reach "
        "the database: a server database, or the SQLite file of a cluster on this machine), 'api' (the API "
        "process, from the stream), 'auto' (direct for a PostgreSQL URL or a cluster on a loopback address).",
    )
    workers: int = Field(default_factory=lambda: os.cpu_count() or 1, ge=1, le=256)
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    viser: bool = Field(True, description="Run the viser 3-D view server (loopback only) inside the API process.")
    viser_port: int = Field(8080, ge=0, le=65535, description="viser's loopback port; 0: a free port the OS picks.")
    token: str = Field("", description="Bearer token; required when binding a non-loopback host.")
    max_states: int = Field(200, ge=1)
    max_horizon: int = Field(2000, ge=1)
    max_sim_steps: int = Field(200_000, ge=1)
    job_timeout_s: float = Field(600.0, gt=0)
    max_body_bytes: int = Field(2_000_000, ge=1024)
    max_batch_runs: int = Field(10_000, ge=1)
    cors_origins: str = Field("", description="Comma-separated origins; empty: CORS off.")
    chunk_interval_s: float = Field(0.02, gt=0, description="Workers send samples at least this often.")
    chunk_samples: int = Field(100, ge=1, description="... or every this many samples.")
    batch_chunk_interval_s: float = Field(
        0.5,
        gt=0,
        description="Batch members send and store their samples this often (up to 2000 at a time): fewer "
        "transactions per run; someone who follows a member sees it in steps of this length.",
    )
    sqlite_max_pages: int = Field(
        0, ge=0, description="A size limit of the SQLite store in pages (PRAGMA max_page_count, 4 KiB pages); 0: none."
    )

    @model_validator(mode="after")
    def _token_for_remote(self) -> Settings:
        if not is_loopback(self.host) and not self.token:
            raise ValueError(f"binding {self.host} (not loopback) requires MPC_STUDIO_TOKEN")
        return self

    @property
    def db_url(self) -> str:
        if self.database_url:
            url = self.database_url
        else:
            url = f"sqlite:///{(self.data_dir / 'mpc_studio.db').resolve()}"
        if self.sqlite_max_pages and url.startswith("sqlite"):  # read by Store (workers open the same URL)
            url += ("&" if "?" in url else "?") + f"max_page_count={self.sqlite_max_pages}"
        return url
