"""The export's rows: `Exporter.samples()` yields one `Sample` per prompt; `export_dataset` writes
them with `DatasetWriter` and the manifest."""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from storage import occupancy as occ
from storage.export.features import (AFFECTED, N_EYE, N_FACE, group_layout, parse_agents,
                                     parse_face, parse_gaze, parse_goal, parse_pose)
from storage.export.manifest import Stats, build_manifest
from storage.export.options import NS, ExportError, ExportOptions, Warn
from storage.export.progress import Progress
from storage.export.recording import (EFFECTS_TOPIC, KINDS, STATE_KINDS, WINDOW_KINDS,
                                      Recording)
from storage.export.resample import (Brackets, StateStream, Stream, decode_json, lerp,
                                     lerp_angle, wrap)
from storage.export.timeline import Timeline
from storage.export.writer import DatasetWriter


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

class Exporter:
    """Reads a data folder and yields samples; collects warnings and the source recordings."""

    def __init__(self, data_dir: Path, options: ExportOptions = ExportOptions(), *,
                 sessions: list[str] | None = None, warn: Warn | None = None,
                 database_url: str | None = None):
        self.data_dir = Path(data_dir)
        # The server's database: SEAN_TOGETHER_DATABASE_URL (PostgreSQL) or the data folder's
        # SQLite file, as `sean-together serve` chooses it.
        self.database_url = database_url or os.environ.get("SEAN_TOGETHER_DATABASE_URL")
        self.options = options
        self.warnings: list[str] = []
        self._warn_out = warn if warn is not None else (lambda m: print(f"warning: {m}",
                                                                          file=sys.stderr))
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

    def _load_sessions(self, wanted: list[str] | None) -> list[SessionInfo]:
        from storage.db import Database

        if self.database_url:
            db = Database(self.database_url)
        else:
            db_path = self.data_dir / "sean-together.db"
            if not db_path.exists():
                raise ExportError(f"no database at {db_path}")
            db = Database(f"sqlite:///{db_path}")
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
                prompts = sorted(db.prompts(session_id=row.id),
                                 key=lambda p: (p.opened_at_ns, p.prompt_id))
                if not self.options.all_prompts:
                    prompts = [p for p in prompts if p.outcome == "answered"]
                ratings: dict[str, dict[str, int]] = {}
                for answer in db.answers(session_id=row.id):
                    ratings.setdefault(answer.prompt_id, {})[answer.question_id] = answer.rating
                infos.append(SessionInfo(
                    row.id, row.study_id, row.study_toml, row.mode, row.seed, row.time_scale,
                    row.participant_id, participant.code if participant else "", row.status,
                    row.recording, prompts, ratings))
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
        """`<id>.mcap`, then the parts after restarts, `<id>.1.mcap`, `<id>.2.mcap`, ..."""
        directory = self.data_dir / "recordings"
        paths = []
        first = directory / f"{info.id}.mcap"
        if first.exists():
            paths.append(first)
        numbered = []
        for path in directory.glob(f"{info.id}.*.mcap"):
            middle = path.name[len(info.id) + 1:-len(".mcap")]
            if middle.isdigit():
                numbered.append((int(middle), path))
        paths += [p for _, p in sorted(numbered)]
        if not paths and info.recording_column and Path(info.recording_column).exists():
            paths.append(Path(info.recording_column))
        return paths

    # -- samples ---------------------------------------------------------------------------

    def samples(self) -> Iterator[Sample]:
        for info in self.session_infos:
            yield from self._session_samples(info)

    def _skip(self, info: SessionInfo, reason: str) -> None:
        self.warn(f"session {info.id}: {reason}; its {len(info.prompts)} samples are skipped")
        self.skipped_sessions.append({"session_id": info.id, "reason": reason,
                                      "prompts": len(info.prompts)})

    def _session_samples(self, info: SessionInfo) -> Iterator[Sample]:
        if not info.prompts:
            return
        try:
            prepared = self._prepare(info)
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
                    sample = self._sample(info, prompt, study, recording, timeline, state,
                                          started, damaged, with_data)
                except Exception as exc:
                    self.warn(f"{label}: prompt {prompt.prompt_id} cannot be exported "
                              f"({type(exc).__name__}: {exc}); skipped")
                    self.skipped_samples.append(f"{info.id}/{prompt.prompt_id}")
                    continue
                yield sample
            for kind in KINDS:
                extra = state[kind].damaged if kind in state and state[kind] else 0
                if damaged[kind] + extra:
                    self.warn(f"{label}: stream {kind}: {damaged[kind] + extra} damaged messages "
                              f"skipped; the steps that needed them are masked if no other "
                              f"sample was close enough")
                if recording.streams.get(kind) and not with_data[kind]:
                    self.warn(f"{label}: stream {kind}: no data in any window; "
                              f"{AFFECTED[kind]} masked")
        finally:
            recording.close()

    def _prepare(self, info: SessionInfo):
        """Open a session's recording and read what every window needs: the timeline of
        running time, the state streams. None if the session is skipped."""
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
            self.warn(f"{label}: has not ended (status {info.status}); its recording may be "
                      f"incomplete")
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
            started = next((int(e["due"]) for e in effects if e.get("kind") == "task_started"),
                           timeline.segments[0].wall0)
            for kind in KINDS:
                if not recording.streams.get(kind):
                    self.warn(f"{label}: stream {kind}: not in the recording; "
                              f"{AFFECTED[kind]} masked")
            study = self._study(info)
            # The database and the effects must agree on when each prompt opened.
            walls, _ = timeline.to_wall(np.array([int(p.active_ns) for p in info.prompts]))
            off = [p.prompt_id for p, w in zip(info.prompts, walls.tolist())
                   if abs(w - int(p.due_ns)) > 1_000_000]
            if off:
                self.warn(f"{label}: {len(off)} prompts ({', '.join(off[:3])}) are due at "
                          f"other times in the database than their active time in the recorded "
                          f"effects; their windows follow the effects")
            state = {k: StateStream(recording.all_messages(k), k) if recording.streams.get(k)
                     else None for k in STATE_KINDS}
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
                    effect = decode_json(messages.payload(i))
                    int(effect["due"]), int(effect["active"]), effect["kind"]
                    effects.append(effect)
                except (ValueError, KeyError, TypeError, AttributeError):
                    damaged += 1
        if damaged:
            self.warn(f"{label}: {EFFECTS_TOPIC}: {damaged} damaged messages skipped")
        paused = {(e.get("prompt") or {}).get("id") for e in effects if e["kind"] == "pause"}
        missing = [p.prompt_id for p in info.prompts if p.prompt_id not in paused]
        if not effects or damaged or missing:
            problem = ("not in the recording" if not effects else
                       f"without the pauses of {', '.join(missing[:3])}"
                       f"{' ...' if len(missing) > 3 else ''}" if missing else "damaged")
            # The engine is deterministic: its effects follow from the logged events.
            try:
                replayed = self._effects_from_log(info)
            except Exception as exc:  # an event log the engine refuses: keep what was recorded
                replayed = []
                problem += f" (and the event log cannot be replayed: {exc})"
            if replayed:
                self.warn(f"{label}: {EFFECTS_TOPIC} {problem}; pauses taken from the database's "
                          f"event log instead")
                effects = replayed
            else:
                self.warn(f"{label}: {EFFECTS_TOPIC} {problem}, and the database has no event "
                          f"log to rebuild them; windows use the effects that were recorded")
        # Stable: effects of one step share their due and keep the engine's order.
        return sorted(effects, key=lambda e: int(e["due"]))

    def _effects_from_log(self, info: SessionInfo) -> list[dict]:
        from protocol.engine import EVENT_ADAPTER, Engine
        from storage.db import Database

        db = Database(f"sqlite:///{self.data_dir / 'sean-together.db'}")
        try:
            engine = Engine(self._study(info), info.seed)
            out = []
            for row in db.events(session_id=info.id, engine_only=True):
                event = EVENT_ADAPTER.validate_python(json.loads(row.payload))
                out.extend(effect.model_dump() for effect in engine.handle(event))
            return out
        finally:
            db.close()

    def _sample(self, info: SessionInfo, prompt, study, recording: Recording,
                timeline: Timeline, state: dict, started: int, damaged: dict,
                with_data: dict) -> Sample:
        opt = self.options
        T, tol = opt.steps, opt.tolerance_ns
        end = int(prompt.active_ns)
        steps = end - opt.step_ns * np.arange(T - 1, -1, -1, dtype=np.int64)
        step_ok = steps >= 0
        wall, step_seg = timeline.to_wall(np.where(step_ok, steps, 0))
        step_ok &= step_seg >= 0
        wall = np.where(step_ok, wall, -1)
        first = steps[0] - tol
        lo_wall, _ = timeline.to_wall(np.array([max(first, 0)]))
        lo_wall = int(lo_wall[0]) if lo_wall[0] >= 0 else timeline.segments[0].wall0
        hi_wall = int(prompt.due_ns)
        messages = recording.window(WINDOW_KINDS, lo_wall, hi_wall, info.time_scale)
        parsers = {"robot_pose": parse_pose, "participant_pose": parse_pose,
                   "pedestrians": parse_agents, "gaze": parse_gaze, "face": parse_face}
        streams = {k: Stream(k, messages[k], timeline, first, end, parsers[k])
                   for k in WINDOW_KINDS}
        br = {k: s.resolve(steps, step_ok, tol) for k, s in streams.items()}
        for k, s in streams.items():
            damaged[k] += s.damaged
            if br[k].ok.any():
                with_data[k] += 1

        arrays: dict[str, np.ndarray] = {"step_wall_ns": wall.astype(np.int64)}
        # The robot: every robot-frame feature needs its pose at the step.
        robot = np.full((T, 3), np.nan)
        r_ok = br["robot_pose"].ok
        if r_ok.any():
            v = streams["robot_pose"].values(3)
            robot[:, :2] = lerp(v[:, :2], br["robot_pose"])
            robot[:, 2] = lerp_angle(v[:, 2], br["robot_pose"])
        robot[~r_ok] = np.nan
        arrays["robot_pose"] = robot.astype(np.float32)
        arrays["robot_pose_mask"] = r_ok.copy()
        cos_r, sin_r = np.cos(robot[:, 2]), np.sin(robot[:, 2])

        def to_robot(x, y):
            dx, dy = x - robot[:, 0], y - robot[:, 1]
            return cos_r * dx + sin_r * dy, -sin_r * dx + cos_r * dy

        # Participant.
        part = np.full((T, 4), np.nan)
        p_ok = br["participant_pose"].ok & r_ok
        if p_ok.any():
            v = streams["participant_pose"].values(3)
            xy = lerp(v[:, :2], br["participant_pose"])
            yaw = lerp_angle(v[:, 2], br["participant_pose"])
            rx, ry = to_robot(xy[:, 0], xy[:, 1])
            rel = yaw - robot[:, 2]
            part = np.stack([rx, ry, np.cos(rel), np.sin(rel)], axis=1)
            part[~p_ok] = np.nan
        arrays["participant_pose"] = part.astype(np.float32)
        arrays["participant_pose_mask"] = p_ok

        # Gaze: yaw and pitch in the map frame; valid is discrete (the latest sample's flag).
        gaze = np.full((T, 3), np.nan)
        g_br = br["gaze"]
        g_ok = g_br.ok & r_ok
        if g_ok.any():
            v = streams["gaze"].values(3)
            yaw = lerp_angle(v[:, 0], g_br) - robot[:, 2]
            pitch = lerp(v[:, 1], g_br)
            valid_src = np.where(g_br.prev >= 0, g_br.prev, g_br.a)
            g_ok &= v[valid_src, 2] > 0.5
            gaze = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw),
                             np.sin(pitch)], axis=1)
            gaze[~g_ok] = np.nan
        arrays["gaze_direction"] = gaze.astype(np.float32)
        arrays["gaze_direction_mask"] = g_ok

        # Face: 73 values, linear; eye_valid / lip_valid discrete.
        face = np.full((T, N_FACE), np.nan)
        f_mask = np.zeros((T, N_FACE), bool)
        f_br = br["face"]
        if f_br.ok.any():
            v = streams["face"].values(N_FACE + 2)
            face = lerp(v[:, :N_FACE], f_br)
            flag_src = np.where(f_br.prev >= 0, f_br.prev, f_br.a)
            eye = f_br.ok & (v[flag_src, N_FACE] > 0.5)
            lip = f_br.ok & (v[flag_src, N_FACE + 1] > 0.5)
            f_mask[:, :N_EYE] = eye[:, None]
            f_mask[:, N_EYE:] = lip[:, None]
            face[~f_mask] = np.nan
        arrays["facial"] = face.astype(np.float32)
        arrays["facial_mask"] = f_mask

        # Other pedestrians.
        arrays.update(self._agents(streams["pedestrians"], br["pedestrians"], robot, r_ok))

        # Goal and occupancy: state, the latest message at or before the step.
        goal = np.full((T, 2), np.nan)
        goal_ok = np.zeros(T, bool)
        if state["goal"] is not None:
            values, ok = state["goal"].at(wall, step_ok & r_ok, parse_goal, 2)
            gx, gy = to_robot(values[:, 0], values[:, 1])
            goal_ok = ok
            goal = np.stack([gx, gy], axis=1)
            goal[~goal_ok] = np.nan
            if goal_ok.any():
                with_data["goal"] += 1
        arrays["goal"] = goal.astype(np.float32)
        arrays["goal_mask"] = goal_ok

        px = opt.occupancy_px
        grid_img = np.full((T, px, px), occ.UNKNOWN, np.int8)
        o_ok = np.zeros(T, bool)
        if state["occupancy"] is not None:
            grids, o_ok = state["occupancy"].grids_at(wall, step_ok & r_ok)
            for g in sorted(set(i for i in grids.tolist() if i >= 0)):
                rows = np.flatnonzero(grids == g)
                grid_img[rows] = occ.crop(state["occupancy"].grid(g), robot[rows],
                                          size_m=opt.occupancy_size_m, px=px)
            if o_ok.any():
                with_data["occupancy"] += 1
        arrays["occupancy"] = grid_img
        arrays["occupancy_mask"] = o_ok
        if self.encoder is not None:
            emb = np.full((T, occ.EMBEDDING_DIM), np.nan, np.float32)
            if o_ok.any():
                emb[o_ok] = self.encoder.embed(grid_img[o_ok])
            arrays["map_resnet18"] = emb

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

    def _agents(self, stream: Stream, br: Brackets, robot: np.ndarray,
                r_ok: np.ndarray) -> dict[str, np.ndarray]:
        """Other pedestrians at each step in the robot frame: within the radius (and field of
        view), nearest first (ties by id), padded or cut to max_people."""
        opt = self.options
        T, K = opt.steps, opt.max_people
        poses = np.full((T, K, 4), np.nan)
        mask = np.zeros((T, K), bool)
        count = np.full(T, -1, np.int16)
        rows, names = [], []  # per agent of each step: (step, x, y, yaw) in the map frame
        for k in np.flatnonzero(br.ok & r_ok).tolist():
            ids_a, pa = stream.decoded[int(br.a[k])]
            pos = pa
            w = float(br.w[k])
            if w > 0 and br.b[k] != br.a[k] and len(ids_a):
                ids_b, pb = stream.decoded[int(br.b[k])]
                where_b = {pid: i for i, pid in enumerate(ids_b)}
                j = np.array([where_b.get(pid, -1) for pid in ids_a])
                both = j >= 0
                if both.any():
                    pos = pa.copy()
                    other = pb[j[both]]
                    pos[both, :2] = pa[both, :2] * (1 - w) + other[:, :2] * w
                    pos[both, 2] = wrap(pa[both, 2] + w * wrap(other[:, 2] - pa[both, 2]))
            count[k] = 0
            if len(ids_a):
                rows.append(np.column_stack([np.full(len(ids_a), k), pos]))
                names.extend(ids_a)
        if not rows:
            return {"nearby_agents_pose": poses.astype(np.float32), "nearby_agents_mask": mask,
                    "nearby_agents_count": count}
        table = np.concatenate(rows)
        step = table[:, 0].astype(np.int64)
        rx, ry, ryaw = robot[step, 0], robot[step, 1], robot[step, 2]
        c, s = np.cos(ryaw), np.sin(ryaw)
        dx, dy = table[:, 1] - rx, table[:, 2] - ry
        x, y = c * dx + s * dy, -s * dx + c * dy
        dist = np.hypot(x, y)
        keep = dist <= opt.radius_m
        if opt.fov_deg is not None:
            rear_deg = opt.rear_fov_deg if opt.rear_fov_deg is not None else opt.fov_deg
            bearing = np.abs(np.arctan2(y, x))
            keep &= ((bearing <= math.radians(opt.fov_deg) / 2)
                     | (bearing >= math.pi - math.radians(rear_deg) / 2))
        idx = np.flatnonzero(keep)
        id_rank = np.unique(np.array(names, dtype=object)[idx].astype(str), return_inverse=True)[1]
        order = idx[np.lexsort((id_rank, dist[idx], step[idx]))]
        steps_kept = step[order]
        per_step = np.bincount(steps_kept, minlength=T)
        count[per_step > 0] = per_step[per_step > 0]
        first = np.concatenate([[0], np.cumsum(per_step)[:-1]])
        slot = np.arange(len(order)) - first[steps_kept]
        take = slot < K
        o, st, sl = order[take], steps_kept[take], slot[take]
        rel = table[o, 3] - ryaw[o]
        poses[st, sl] = np.column_stack([x[o], y[o], np.cos(rel), np.sin(rel)])
        mask[st, sl] = True
        return {"nearby_agents_pose": poses.astype(np.float32), "nearby_agents_mask": mask,
                "nearby_agents_count": count}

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


def export_dataset(data_dir: Path, out: Path, options: ExportOptions = ExportOptions(), *,
                   sessions: list[str] | None = None, progress: bool = True,
                   warn: Warn | None = None, force: bool = False,
                   database_url: str | None = None,
                   on_progress: Callable[[int, int], None] | None = None) -> ExportReport:
    """Export a data folder (database + recordings) to OUT; see docs/dataset.md.
    `on_progress(done, total)` is called after every sample (the console's progress bar)."""
    exporter = Exporter(data_dir, options, sessions=sessions, warn=warn,
                        database_url=database_url)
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
    return ExportReport(Path(out), writer.count, len(stats.sessions),
                        exporter.skipped_sessions, exporter.warnings, manifest)
