"""The data folder's layout, in one place: where a server keeps its database, its recordings and
its exports, and how the export, the recovery and the doctor find them again.

```
DATA_DIR/
  sean-together.db           the SQLite database, unless a database URL names another one
  recordings/<id>.mcap       a session's recording; after server restarts <id>.1.mcap, ...
  recordings/<name>.damaged  the original of a recording the server repaired
  exports/<job>/, <job>.zip  exports started from the console
```

`storage/` never reads the server's environment: whoever knows the database URL (the server's
settings, the command line) passes it in.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from storage.db import Database
from storage.errors import StorageError

DATABASE_FILE = "sean-together.db"
RECORDINGS = "recordings"
EXPORTS = "exports"
_PART = re.compile(r"^(?P<session>.+?)(?:\.(?P<n>[1-9][0-9]*))?\.mcap$")


class DatabaseNotFound(StorageError):
    """There is no database where the layout says, and the caller asked not to create one."""


@dataclass(frozen=True)
class DataLayout:
    data_dir: Path
    database_url: str | None = None  # None: SQLite at `database_file`

    def __post_init__(self):
        object.__setattr__(self, "data_dir", Path(self.data_dir))
        if self.database_url is not None and not self.database_url.strip():
            raise ValueError("an empty database URL")

    # -- the database -------------------------------------------------------------------------

    @property
    def database_file(self) -> Path:
        return self.data_dir / DATABASE_FILE

    @property
    def url(self) -> str:
        """The SQLAlchemy URL of the database: the one given, else the data folder's SQLite."""
        return self.database_url or f"sqlite:///{self.database_file}"

    def describe_database(self) -> str:
        """Where the database is, for messages (a URL without its password)."""
        if self.database_url is None:
            return str(self.database_file)
        from sqlalchemy.engine import make_url

        try:
            return make_url(self.database_url).render_as_string(hide_password=True)
        except Exception:  # noqa: BLE001 - a URL SQLAlchemy cannot parse: say so, show nothing
            return "an unparseable database URL"

    def open_database(self, *, create: bool = True) -> Database:
        """The database; with `create=False` (readers: the export), DatabaseNotFound instead of
        creating an SQLite file or the tables of an empty database."""
        if not create and self.url.startswith("sqlite:///") and self.url != "sqlite:///:memory:":
            path = Path(self.url.removeprefix("sqlite:///"))
            if not path.is_file():
                raise DatabaseNotFound(f"no database at {path}")
        db = Database(self.url, create=create)
        if not create and not db.has_tables():
            db.close()
            raise DatabaseNotFound(f"{self.describe_database()} holds no sean-together tables")
        return db

    # -- recordings ---------------------------------------------------------------------------

    @property
    def recordings_dir(self) -> Path:
        return self.data_dir / RECORDINGS

    def recording_part(self, session_id: str, n: int = 0) -> Path:
        """Part n of a session's recording: `<id>.mcap` for the first, `<id>.<n>.mcap` after."""
        if n < 0:
            raise ValueError(f"part {n}")
        name = f"{session_id}.mcap" if n == 0 else f"{session_id}.{n}.mcap"
        return self.recordings_dir / name

    def recording_parts(self, session_id: str) -> list[Path]:
        """The parts of a session's recording that exist, in order."""
        numbered = []
        if self.recordings_dir.is_dir():
            for path in self.recordings_dir.glob(f"{session_id}*.mcap"):
                part = part_of(path)
                if part is not None and part[0] == session_id:
                    numbered.append((part[1], path))
        return [path for _, path in sorted(numbered)]

    def next_recording_part(self, session_id: str) -> Path:
        """Where a (re)started session records next: the first part that does not exist."""
        n = 0
        while self.recording_part(session_id, n).exists():
            n += 1
        return self.recording_part(session_id, n)

    def recordings(self) -> list[Path]:
        """Every recording part in the folder (not the `.damaged` originals), by name."""
        if not self.recordings_dir.is_dir():
            return []
        return sorted(p for p in self.recordings_dir.glob("*.mcap") if p.is_file())

    # -- exports ------------------------------------------------------------------------------

    @property
    def exports_dir(self) -> Path:
        return self.data_dir / EXPORTS


def part_of(path: Path) -> tuple[str, int] | None:
    """(session id, part number) of a recording file's name, or None if it is not one."""
    match = _PART.match(Path(path).name)
    if match is None:
        return None
    return match["session"], int(match["n"] or 0)
