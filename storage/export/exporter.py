"""The export's rows: `Exporter.samples()` yields one `Sample` per prompt; `export_dataset` writes
them with `DatasetWriter` and the manifest."""

from __future__ import annotations

import hashlib
import json
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy.exc import SQLAlchemyError

from storage import occupancy as occ
from storage.db import Database
from storage.export.features import AFFECTED, group_layout, resampled_window, window_features
from storage.export.manifest import Stats, build_manifest
from storage.export.options import NS, ExportError, ExportOptions, Warn
from storage.export.progress import Progress
from storage.export.recording import EFFECTS_TOPIC, KINDS, STATE_KINDS, WINDOW_KINDS, Recording
from storage.export.resample import StateStream
from storage.export.timeline import Steps, Timeline, window_steps
from storage.export.writer import DatasetWriter
from storage.layout import DatabaseNotFound, DataLayout


@dataclass
class Sample:
    """One row of the dataset: features (arrays over the window's steps), labels, metadata."""

    meta: dict[str, Any]
    ratings: dict[str, int]
    low: dict[str, bool]
    arrays: dict[str, np.ndarray]


@dataclass
class SessionInfo:
    id: str
    study_id: str
    study_toml: str
    mode: str
    seed: int
    time_scale: float
    participant_id: str
    participant_code: str
    status: str
    recording_column: str | None
    prompts: list  # storage.db.PromptRow, in the order they opened
    ratings: dict[str, dict[str, int]]  # prompt id -> question id -> rating


@dataclass
class Source:
    session_id: str
    path: Path
    status: str = "pending"
    sha256: str | None = None
    size: int | None = None


def _due(effect: dict) -> int:
    return int(effect["due"])


class Exporter:
    """Reads a data folder and yields samples; collects warnings and the source recordings."""

    def __init__(
        self,
        data_dir: Path,
        options: ExportOptions = ExportOptions(),
        *,
        sessions: list[str] | None = None,
        warn: Warn | None = None,
        database_url: str | None = None,
    ):
        """`database_url`: the database the server wrote (its SEAN_TOGETHER_DATABASE_URL, e.g.
        PostgreSQL); None for the data folder's SQLite file. The export only reads it: a
        database that is not there is an ExportError, never created."""
        self.layout = DataLayout(Path(data_dir), database_url)
        self.data_dir = self.layout.data_dir
        self.options = options
        self.warnings: list[str] = []
        self._warn_out = (
            warn if warn is not None else (lambda m: print(f"warning: {m}", file=sys.stderr))
        )
        self.sources: list[Source] = []
        self.skipped_sessions: list[dict] = []
        self.skipped_samples: list[str] = []
        self.session_infos = self._load_sessions(sessions)
        self.studies: dict[str, Any] = {}
        self.question_ids = self._question_ids()
        self.encoder = None
        if options.resnet_weights is not None:
            self.encoder = occ.ResNet18Encoder(Path(options.resnet_weights))

    def warn(self, message: str) -> None:
        self.warnings.append(message)
        self._warn_out(message)

    # -- the database ----------------------------------------------------------------------

    def _database(self) -> Database:
        try:
            return self.layout.open_database(create=False)
        except DatabaseNotFound as exc:
            raise ExportError(str(exc)) from None
        except SQLAlchemyError as exc:  # a server that is down, a wrong password, ...
            raise ExportError(
                f"cannot read the database {self.layout.describe_database()}: "
                f"{type(exc).__name__}: {str(exc).splitlines()[0]}"
            ) from None

    def _load_sessions(self, wanted: list[str] | None) -> list[SessionInfo]:
        db = self._database()
        try:
            rows = db.list_sessions()
            by_id = {r.id: r for r in rows}
            if wanted:
                unknown = [s for s in wanted if s not in by_id]
                if unknown:
                    raise ExportError(f"not in the database: {', '.join(unknown)}")
                rows = [by_id[s] for s in dict.fromkeys(wanted)]
            rows = sorted(rows, key=lambda r: (r.created_at, r.id))
            infos = []
            for row in rows:
                participant = db.get_participant(participant_id=row.participant_id)
                prompts = sorted(
                    db.prompts(session_id=row.id), key=lambda p: (p.opened_at_ns, p.prompt_id)
                )
                if not self.options.all_prompts:
                    prompts = [p for p in prompts if p.outcome == "answered"]
                ratings: dict[str, dict[str, int]] = {}
                for answer in db.answers(session_id=row.id):
                    ratings.setdefault(answer.prompt_id, {})[answer.question_id] = answer.rating
                infos.append(
                    SessionInfo(
                        row.id,
                        row.study_id,
                        row.study_toml,
                        row.mode,
                        row.seed,
                        row.time_scale,
                        row.participant_id,
                        participant.code if participant else "",
                        row.status,
                        row.recording,
                        prompts,
                        ratings,
                    )
                )
            return infos
        finally:
            db.close()

    def _study(self, info: SessionInfo):
        from protocol.study import parse_study

        key = hashlib.sha256(info.study_toml.encode()).hexdigest()
        if key not in self.studies:
            self.studies[key] = parse_study(info.study_toml, source=f"session {info.id}")
        return self.studies[key]

    def _question_ids(self) -> list[str]:
        ids: list[str] = []
        for info in self.session_infos:
            for q in self._study(info).questions:
                if q.id not in ids:
                    ids.append(q.id)
        return ids

    def expected_samples(self) -> int:
        return sum(len(info.prompts) for info in self.session_infos)

    def recording_paths(self, info: SessionInfo) -> list[Path]:
        """`<id>.mcap`, then the parts after restarts, `<id>.1.mcap`, `<id>.2.mcap`, ...; or the
        session's recording column, when the data folder has none (a folder moved since)."""
        paths = self.layout.recording_parts(info.id)
        if not paths and info.recording_column and Path(info.recording_column).exists():
            paths.append(Path(info.recording_column))
        return paths

    # -- samples ---------------------------------------------------------------------------

    def samples(self) -> Iterator[Sample]:
        for info in self.session_infos:
            yield from self._session_samples(info)

    def _skip(self, info: SessionInfo, reason: str) -> None:
        self.warn(f"session {info.id}: {reason}; its {len(info.prompts)} samples are skipped")
        self.skipped_sessions.append(
            {"session_id": info.id, "reason": reason, "prompts": len(info.prompts)}
        )

    def _session_samples(self, info: SessionInfo) -> Iterator[Sample]:
        if not info.prompts:
            return
        try:
            prepared = self.prepare(info)
        except Exception as exc:  # data no rule above foresaw: this session, not the export
            self._skip(info, f"cannot be read ({type(exc).__name__}: {exc})")
            return
        if prepared is None:
            return
        recording, study, timeline, state, started = prepared
        label = f"session {info.id}"
        damaged = {k: 0 for k in KINDS}
        with_data = {k: 0 for k in KINDS}
        try:
            for prompt in info.prompts:
                try:
                    sample = self._sample(
                        info, prompt, study, recording, timeline, state, started, damaged, with_data
                    )
                except Exception as exc:
                    self.warn(
                        f"{label}: prompt {prompt.prompt_id} cannot be exported "
                        f"({type(exc).__name__}: {exc}); skipped"
                    )
                    self.skipped_samples.append(f"{info.id}/{prompt.prompt_id}")
                    continue
                yield sample
            for kind in KINDS:
                extra = state[kind].damaged if kind in state and state[kind] else 0
                if damaged[kind] + extra:
                    self.warn(
                        f"{label}: stream {kind}: {damaged[kind] + extra} damaged messages "
                        f"skipped; the steps that needed them are masked if no other "
                        f"sample was close enough"
                    )
                if recording.streams.get(kind) and not with_data[kind]:
                    self.warn(
                        f"{label}: stream {kind}: no data in any window; {AFFECTED[kind]} masked"
                    )
        finally:
            recording.close()

    def prepare(self, info: SessionInfo):
        """Open a session's recording and read what every window needs: (recording, study,
        timeline of running time, state streams, start time), or None if the session is skipped.
        The caller closes the recording."""
        label = f"session {info.id}"
        paths = self.recording_paths(info)
        sources = [Source(info.id, p) for p in paths]
        self.sources.extend(sources)
        for source in sources:
            source.size, source.sha256 = sha256_of(source.path)
        if not paths:
            self._skip(info, "no recording found")
            return None
        if info.status not in ("ended", "interrupted", "created"):
            self.warn(
                f"{label}: has not ended (status {info.status}); its recording may be incomplete"
            )
        recording = Recording(paths, self.warn, label)
        try:
            for source in sources:
                source.status = recording.part_status.get(source.path, "unreadable")
            if not recording.parts:
                self._skip(info, "no part of its recording can be read")
                recording.close()
                return None
            effects = self._effects(info, recording, label)
            timeline = Timeline.from_effects(effects)
            if not timeline.segments:
                self._skip(info, "no running time in its effects")
                recording.close()
                return None
            started = next(
                (int(e["due"]) for e in effects if e.get("kind") == "task_started"),
                timeline.segments[0].wall0,
            )
            for kind in KINDS:
                if not recording.streams.get(kind):
                    self.warn(
                        f"{label}: stream {kind}: not in the recording; {AFFECTED[kind]} masked"
                    )
            study = self._study(info)
            # The database and the effects must agree on when each prompt opened.
            walls, _ = timeline.to_wall(np.array([int(p.active_ns) for p in info.prompts]))
            off = [
                p.prompt_id
                for p, w in zip(info.prompts, walls.tolist())
                if abs(w - int(p.due_ns)) > 1_000_000
            ]
            if off:
                self.warn(
                    f"{label}: {len(off)} prompts ({', '.join(off[:3])}) are due at "
                    f"other times in the database than their active time in the recorded "
                    f"effects; their windows follow the effects"
                )
            state = {
                k: StateStream(recording.all_messages(k), k) if recording.streams.get(k) else None
                for k in STATE_KINDS
            }
        except BaseException:
            recording.close()
            raise
        return recording, study, timeline, state, started

    def _effects(self, info: SessionInfo, recording: Recording, label: str) -> list[dict]:
        effects = []
        damaged = 0
        if recording.effects_channel:
            messages = recording.all_messages(EFFECTS_TOPIC)
            for i in range(len(messages)):
                try:
                    effect = messages.load(i)
                    int(effect["due"]), int(effect["active"]), effect["kind"]
                    effects.append(effect)
                except (ValueError, KeyError, TypeError, AttributeError):
                    damaged += 1
        if damaged:
            self.warn(f"{label}: {EFFECTS_TOPIC}: {damaged} damaged messages skipped")
        # Stable: effects of one step share their due and keep the engine's order.
        effects.sort(key=_due)
        paused = {(e.get("prompt") or {}).get("id") for e in effects if e["kind"] == "pause"}
        missing = [p.prompt_id for p in info.prompts if p.prompt_id not in paused]
        # A start while running: a part cut short by a crash lost the stop before it (and
        # perhaps more), where the rebuilt session went on in the next part.
        lost = Timeline.from_effects(effects).stops_lost
        if not effects or damaged or missing or lost:
            problem = (
                "not in the recording"
                if not effects
                else f"without the pauses of {', '.join(missing[:3])}"
                f"{' ...' if len(missing) > 3 else ''}"
                if missing
                else "damaged"
                if damaged
                else f"without the stop before {lost} later start(s) (a part cut short)"
            )
            # The engine is deterministic: its effects follow from the logged events.
            try:
                replayed = self._effects_from_log(info)
            except Exception as exc:  # an event log the engine refuses: keep what was recorded
                replayed = []
                problem += f" (and the event log cannot be replayed: {exc})"
            if replayed:
                self.warn(
                    f"{label}: {EFFECTS_TOPIC} {problem}; pauses taken from the database's "
                    f"event log instead"
                )
                effects = sorted(replayed, key=_due)
            else:
                self.warn(
                    f"{label}: {EFFECTS_TOPIC} {problem}, and the database has no event "
                    f"log to rebuild them; windows use the effects that were recorded"
                )
        return effects

    def _effects_from_log(self, info: SessionInfo) -> list[dict]:
        from protocol.engine import EVENT_ADAPTER, Engine

        db = self._database()  # the one the sessions came from, whichever it is
        try:
            engine = Engine(self._study(info), info.seed)
            out: list[dict[str, Any]] = []
            for row in db.events(session_id=info.id, engine_only=True):
                event = EVENT_ADAPTER.validate_python(json.loads(row.payload))
                out.extend(effect.model_dump() for effect in engine.handle(event))
            return out
        finally:
            db.close()

    def steps_of(self, prompt, timeline: Timeline) -> Steps:
        """The steps of a prompt's window."""
        opt = self.options
        return window_steps(
            timeline,
            int(prompt.active_ns),
            int(prompt.due_ns),
            count=opt.steps,
            step_ns=opt.step_ns,
            tolerance_ns=opt.tolerance_ns,
        )

    def _sample(
        self,
        info: SessionInfo,
        prompt,
        study,
        recording: Recording,
        timeline: Timeline,
        state: dict,
        started: int,
        damaged: dict,
        with_data: dict,
    ) -> Sample:
        opt = self.options
        steps = self.steps_of(prompt, timeline)
        messages = recording.window(WINDOW_KINDS, steps.lo_wall, steps.hi_wall)
        window = resampled_window(steps, messages, state, timeline, opt)
        for k, s in window.streams.items():
            damaged[k] += s.damaged
            if window.brackets[k].ok.any():
                with_data[k] += 1
        arrays = window_features(window, opt, self.encoder)
        for kind in STATE_KINDS:
            if arrays[f"{kind}_mask"].any():
                with_data[kind] += 1

        ratings = info.ratings.get(prompt.prompt_id, {}) if prompt.outcome == "answered" else {}
        low = {q.id: q.is_low(ratings[q.id]) for q in study.questions if q.id in ratings}
        meta = {
            "sample_id": f"{info.id}/{prompt.prompt_id}",
            "session_id": info.id,
            "prompt_id": prompt.prompt_id,
            "participant_id": info.participant_id,
            "participant_code": info.participant_code,
            "study_id": info.study_id,
            "mode": info.mode,
            "task_index": int(prompt.task_index),
            "phase": prompt.phase,
            "behaviour_before": prompt.from_behaviour,
            "behaviour_after": prompt.to_behaviour,
            "outcome": prompt.outcome or "open",
            "session_time_s": (int(prompt.due_ns) - started) / NS,
            "active_time_s": int(prompt.active_ns) / NS,
            "task_time_s": int(prompt.t_ns) / NS,
            "prompt_due_ns": int(prompt.due_ns),
        }
        return Sample(meta, ratings, low, arrays)


def sha256_of(path: Path) -> tuple[int | None, str | None]:
    try:
        digest = hashlib.sha256()
        with open(path, "rb") as handle:
            while block := handle.read(1 << 20):
                digest.update(block)
        return path.stat().st_size, digest.hexdigest()
    except OSError:
        return None, None


@dataclass
class ExportReport:
    out: Path
    samples: int
    sessions: int
    skipped_sessions: list[dict]
    warnings: list[str]
    manifest: dict = field(repr=False)


def export_dataset(
    data_dir: Path,
    out: Path,
    options: ExportOptions = ExportOptions(),
    *,
    sessions: list[str] | None = None,
    progress: bool = True,
    warn: Warn | None = None,
    force: bool = False,
    database_url: str | None = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> ExportReport:
    """Export a data folder (database + recordings) to OUT; see docs/dataset.md.
    `on_progress(done, total)` is called after every sample (the console's progress bar)."""
    exporter = Exporter(data_dir, options, sessions=sessions, warn=warn, database_url=database_url)
    layout = group_layout(options, resnet=exporter.encoder is not None)
    writer = DatasetWriter(out, layout, exporter.question_ids, force=force)
    bar = Progress(exporter.expected_samples(), enabled=progress)
    stats = Stats(exporter.question_ids, layout)
    try:
        for sample in exporter.samples():
            writer.append(sample)
            stats.add(sample)
            bar.update(writer.count, sample.meta["session_id"])
            if on_progress is not None:
                on_progress(writer.count, bar.total)
        bar.close()
        manifest = build_manifest(exporter, layout, stats, writer.count)
        writer.finish(manifest)
    except BaseException:
        bar.close()
        writer.abort()
        raise
    return ExportReport(
        Path(out),
        writer.count,
        len(stats.sessions),
        exporter.skipped_sessions,
        exporter.warnings,
        manifest,
    )
