"""Server settings, from the environment with the prefix SEAN_TOGETHER_ (or from the CLI)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

from storage.layout import DataLayout


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SEAN_TOGETHER_")

    data_dir: Path = Path("data")
    database_url: str | None = Field(
        default=None,
        description="SQLAlchemy URL; default SQLite at DATA_DIR/sean-together.db. "
        "PostgreSQL: postgresql+psycopg://user:pass@host/db",
    )
    experimenter_token: SecretStr | None = None
    time_scale: float = Field(
        default=1.0,
        gt=0,
        description="Demos and tests only: >1 runs the "
        "server clock that many times faster; recorded in every session.",
    )
    public_url: str | None = Field(
        default=None,
        description="Base URL that phones can reach, "
        "for join links; default: the URL of the request.",
    )
    hello_timeout_s: float = 10.0
    client_timeout_s: float = Field(
        default=6.0,
        gt=0,
        description="A world, robot or phone "
        "connection the server has heard nothing from for this long "
        "(real seconds) is closed with 4410 and its client marked "
        "away. Clients send something (a ping) at least every 2 s.",
    )
    console_hz: float = 10.0
    model: Path | None = Field(
        default=None,
        description="A model file (sean-together train) "
        "that new sessions predict with unless they name another.",
    )

    @property
    def layout(self) -> DataLayout:
        """The data folder's layout (storage/layout.py): the one place that names its files."""
        return DataLayout(self.data_dir, self.database_url)

    @property
    def db_url(self) -> str:
        return self.layout.url

    @property
    def recordings_dir(self) -> Path:
        return self.layout.recordings_dir


@lru_cache
def get_settings() -> Settings:
    return Settings()
