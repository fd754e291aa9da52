"""Exports started from the console: run `storage.export` in a worker thread, report progress,
and serve the result as a zip. The event loop never runs the export itself."""

from __future__ import annotations

import asyncio
import logging
import secrets
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from server.settings import Settings

log = logging.getLogger("sean_together.exports")


@dataclass
class ExportJob:
    id: str
    sessions: list[str] | None
    out: Path
    status: str = "running"  # running | done | failed
    done: int = 0
    total: int = 0
    samples: int = 0
    warnings: list[str] = field(default_factory=list)
    error: str | None = None
    archive: Path | None = None

    def public(self) -> dict:
        return {
            "id": self.id,
            "status": self.status,
            "done": self.done,
            "total": self.total,
            "samples": self.samples,
            "warnings": self.warnings[-50:],
            "error": self.error,
            "sessions": self.sessions,
        }


class Exports:
    def __init__(self, settings: Settings):
        self.settings = settings
        self.directory = settings.layout.exports_dir
        self.jobs: dict[str, ExportJob] = {}

    def start(self, sessions: list[str] | None) -> ExportJob:
        job = ExportJob(
            id=f"ex_{secrets.token_hex(6)}", sessions=sessions, out=self.directory / "ex"
        )
        job.out = self.directory / job.id
        self.jobs[job.id] = job
        asyncio.get_running_loop().create_task(self._run(job))
        return job

    async def _run(self, job: ExportJob) -> None:
        try:
            await asyncio.to_thread(self._export, job)
            job.status = "done"
        except Exception as exc:  # noqa: BLE001 - reported to the console, logged here
            log.exception("export %s failed", job.id)
            job.status, job.error = "failed", str(exc) or type(exc).__name__

    def _export(self, job: ExportJob) -> None:
        from storage.export import export_dataset

        def progress(done: int, total: int) -> None:  # from the worker thread: plain ints
            job.done, job.total = done, total

        report = export_dataset(
            self.settings.data_dir,
            job.out,
            sessions=job.sessions,
            progress=False,
            warn=job.warnings.append,
            database_url=self.settings.database_url,
            on_progress=progress,
        )
        job.samples = report.samples
        job.done = job.total = report.samples if not job.total else job.total
        job.archive = Path(shutil.make_archive(str(job.out), "zip", root_dir=job.out))
