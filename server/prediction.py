"""Live prediction in a session (docs/prediction.md): the export's features of the last window of
active time, the live model's forest on them, at a steady rate, in a process of its own.

The ingest path hands each message's frames over in one batch (`LivePredictor.frames`: one
append to the session's stream; each frame is its kind, publish time and the JSON bytes the
recorder made of it, nothing packed or parsed again); engine effects go to the same stream. Every
`TICK_S` the server's `PredictionProcess` sends what every session queued to the prediction
process (`server.prediction_worker`) in one write, with the loop's clock; that process owns the
sessions' buffers and models, predicts every window that is due and complete, and writes the
outcomes back. A loop task reads them, and `SessionPrediction` records them on
`/prediction/<question>`, keeps the latest for the console, and stores the prediction at each
prompt's opening next to its answers. The loop never waits on the process; if it dies, every
predicting session runs on without prediction and says so.
"""

from __future__ import annotations

import asyncio
import base64
import gc
import json
import logging
import pickle
import signal
import sys
from collections.abc import Callable, Collection, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from protocol.messages import LivePrediction, Predictions, PromptMark
from protocol.study import RATING_MAX, RATING_MIN, RATINGS
from server.clock import Clock
from server.prediction_worker import (
    PERIOD_NS,
    Outcome,
    SessionSpec,
    cached_model,
    frame_message,
)
from storage.db import PredictionRow
from storage.model import LiveModel, ModelError

if TYPE_CHECKING:
    from server.runner import SessionRunner

log = logging.getLogger("sean_together.prediction")

# The loop sends what the sessions queued this often (real seconds), in one write: a write per
# message would cost the loop a system call each, thousands a second.
TICK_S = 0.02
# Unsent bytes above which the process is taken as stuck (some 8 s of the bench's saturating
# load): it is stopped, and its sessions run on without prediction.
MAX_BACKLOG = 64 * 2**20
# A session's end waits this long for its last windows: the process answers within a tick, but
# not while it is still reading the model of a session created moments before (seconds).
CLOSE_TIMEOUT_S = 10.0
WORKER_MODULE = "server.prediction_worker"

# The /prediction/<question> channel: a Foxglove Plot panel draws `.rating` and `.p_low`
# (and `.probabilities.1` ..) against the window's end (the message's publish time).
PREDICTION_SCHEMA = {
    "type": "object",
    "title": "sean_together.LivePrediction",
    "properties": {
        "question": {"type": "string"},
        "window_end": {"type": "integer", "description": "server clock, ns"},
        "window_active_s": {"type": "number", "description": "session active time, s"},
        "rating": {"type": "integer", "minimum": RATING_MIN, "maximum": RATING_MAX},
        "p_low": {"type": "number", "minimum": 0, "maximum": 1},
        "low": {"type": "boolean"},
        "probabilities": {
            "type": "object",
            "properties": {str(r): {"type": "number"} for r in RATINGS},
        },
        "prompt_id": {
            "type": ["string", "null"],
            "description": "set on the window that ends at a prompt's opening",
        },
        "latency_ms": {"type": "number", "description": "window end to this record"},
    },
    "required": ["question", "window_end", "rating", "p_low", "probabilities"],
}
# The model's input at each prompt's opening, for audits and the equivalence test: every array
# of the window (storage.export.features.group_layout), raw little-endian bytes in base64.
INPUTS_TOPIC = "/prediction/inputs"
INPUTS_SCHEMA = {
    "type": "object",
    "title": "sean_together.PredictionInputs",
    "properties": {
        "prompt_id": {"type": "string"},
        "window_end": {"type": "integer"},
        "window_active": {"type": "integer"},
        "arrays": {
            "type": "object",
            "additionalProperties": {
                "type": "object",
                "properties": {
                    "dtype": {"type": "string"},
                    "shape": {"type": "array"},
                    "base64": {"type": "string"},
                },
            },
        },
    },
}


def encode_arrays(arrays: dict[str, np.ndarray]) -> dict[str, dict]:
    return {
        name: {
            "dtype": a.dtype.str,
            "shape": list(a.shape),
            "base64": base64.b64encode(np.ascontiguousarray(a).tobytes()).decode(),
        }
        for name, a in arrays.items()
    }


def decode_arrays(encoded: dict[str, dict]) -> dict[str, np.ndarray]:
    return {
        name: np.frombuffer(base64.b64decode(e["base64"]), dtype=np.dtype(e["dtype"])).reshape(
            e["shape"]
        )
        for name, e in encoded.items()
    }


class LivePredictor:
    """A session's stream to the prediction process, on the event loop: its batches of frames
    and its effects, in order, until the next tick takes them."""

    def __init__(self) -> None:
        self.pending: list[Sequence[tuple[str, int, bytes | None]] | dict] = []
        self.history_effects = 0  # what the process read back of the earlier parts
        self.history_frames = 0

    def frames(self, frames: Sequence[tuple[str, int, bytes | None]]) -> None:
        """A message's accepted frames: (stream kind, publish time, the JSON bytes recorded of
        its data). Bytes, not the frames' dicts: nothing is packed again, and the pickle that
        carries them to the process copies them as they are. One append per message."""
        self.pending.append(frames)

    def effect(self, effect: dict) -> None:
        self.pending.append(effect)

    def take(self) -> list:
        pending, self.pending = self.pending, []
        return pending


class PredictionProcess:
    """The server's one prediction process (server/prediction_worker.py), shared by all
    predicting sessions: started when the first one starts (or at start, `serve --model`),
    fed every `TICK_S`, its outcomes read by a task; when it dies, its sessions are told."""

    def __init__(self, clock: Clock):
        self.clock = clock
        self.sessions: dict[str, SessionPrediction] = {}
        self.proc: asyncio.subprocess.Process | None = None
        self._spawning: asyncio.Task | None = None
        self._reader: asyncio.Task | None = None
        self._timer: asyncio.TimerHandle | None = None
        self._outbox: list[tuple] = []  # messages not yet written (the process is starting)
        self._closing: dict[str, asyncio.Future] = {}
        self._preloads: dict[str, asyncio.Future] = {}
        self._tasks: set[asyncio.Task] = set()  # sessions' ends waiting on their last windows
        self._stop_reason: str | None = None  # why this server stopped the process
        self._stopping = False
        self.started = 0  # processes started, over the server's life

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def start(self, preload: str | Path | None = None) -> None:
        """Start the process unless it runs; `preload`: have it read this model now."""
        if preload is not None:
            self._outbox.append(("preload", str(Path(preload).resolve())))
        if self._spawning is None:
            self._stopping, self._stop_reason = False, None
            self._spawning = asyncio.get_running_loop().create_task(self._spawn())
            self._arm()
        self._write()

    async def preload(self, path: str | Path, timeout_s: float = 120.0) -> None:
        """Start the process with the server's model (`serve --model`) and wait until it has
        read it (seconds: a forest's file), so that the first session's windows do not wait."""
        path = str(Path(path).resolve())
        future = self._preloads[path] = asyncio.get_running_loop().create_future()
        self.start(preload=path)
        try:
            reason = await asyncio.wait_for(future, timeout_s)
        except TimeoutError:
            reason = f"not read within {timeout_s:.0f} s"
        finally:
            self._preloads.pop(path, None)
        if reason is not None:  # sessions with it say why when they open
            log.error("live prediction: the prediction process cannot read %s: %s", path, reason)

    def attach(self, session: SessionPrediction, spec: SessionSpec) -> None:
        self.start()
        self.sessions[session.runner.id] = session
        self._outbox.append(("open", session.runner.id, spec))
        self._write()

    async def close_session(self, session_id: str) -> None:
        """Send what the session queued and its end; wait (at most `CLOSE_TIMEOUT_S`) until the
        process has predicted its prompts still waiting and their outcomes are recorded."""
        if session_id not in self.sessions:
            return
        future = self._closing.get(session_id)
        if future is None:
            future = self._closing[session_id] = asyncio.get_running_loop().create_future()
            self._flush(then=("close", session_id, self.clock.now()))
        try:
            await asyncio.wait_for(asyncio.shield(future), CLOSE_TIMEOUT_S)
        except TimeoutError:
            log.warning(
                "session %s: the prediction process did not answer the session's end within "
                "%.0f s; its last windows are not recorded",
                session_id,
                CLOSE_TIMEOUT_S,
            )
        finally:
            self._closing.pop(session_id, None)
            self.sessions.pop(session_id, None)

    def finish(self, session_id: str, then: Callable[[], None]) -> None:
        """`close_session`, then `then()`, in a task (the caller is synchronous)."""

        async def finish() -> None:
            try:
                await self.close_session(session_id)
            finally:
                then()

        task = asyncio.get_running_loop().create_task(finish(), name=f"finish-{session_id}")
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def wait_finished(self) -> None:
        while self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)

    async def stop(self) -> None:
        """At the server's shutdown (its sessions' ends awaited first): the process's input
        closed, so that it ends; killed if it does not within a few seconds."""
        await self.wait_finished()
        self._stopping = True
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self._spawning is not None:
            await asyncio.gather(self._spawning, return_exceptions=True)
        proc = self.proc
        if proc is not None:
            if proc.stdin is not None and not proc.stdin.is_closing():
                proc.stdin.close()
            try:
                await asyncio.wait_for(proc.wait(), CLOSE_TIMEOUT_S)
            except TimeoutError:
                proc.kill()
                await proc.wait()
        if self._reader is not None:
            await asyncio.gather(self._reader, return_exceptions=True)

    def kill(self, reason: str) -> None:
        """Stop the process (its sessions run on without prediction, saying `reason`)."""
        if self.proc is not None and self.proc.returncode is None:
            self._stop_reason = reason
            self.proc.kill()

    # -- feeding ------------------------------------------------------------------------------

    def _arm(self) -> None:
        self._timer = asyncio.get_running_loop().call_later(TICK_S, self._tick)

    def _tick(self) -> None:
        self._timer = None
        if self._stopping or self._spawning is None:
            return
        try:
            self._flush()
        except Exception:  # noqa: BLE001 - a fault here must not stop the ticks
            log.exception("live prediction: sending to the prediction process failed")
        self._arm()

    def _flush(self, then: tuple | None = None) -> None:
        streams = {sid: entries for sid, s in self.sessions.items() if (entries := s.take())}
        if self.sessions:
            self._outbox.append(("tick", self.clock.now(), streams))
        if then is not None:
            self._outbox.append(then)
        self._write()

    def _write(self) -> None:
        proc = self.proc
        if proc is None or proc.stdin is None or proc.stdin.is_closing() or not self._outbox:
            return
        out = []
        for message in self._outbox:
            out += frame_message(message)
        self._outbox.clear()
        proc.stdin.writelines(out)
        backlog = proc.stdin.transport.get_write_buffer_size()
        if backlog > MAX_BACKLOG:
            self.kill(
                f"the prediction process fell {backlog / 2**20:.0f} MiB behind the sessions' "
                "frames and was stopped"
            )

    # -- the process ----------------------------------------------------------------------------

    async def _spawn(self) -> None:
        try:
            # stderr is the server's: the process's log lines land in the server's log.
            proc = await asyncio.create_subprocess_exec(
                sys.executable,
                "-m",
                WORKER_MODULE,
                stdin=asyncio.subprocess.PIPE,
                stdout=asyncio.subprocess.PIPE,
            )
        except OSError as exc:
            self._ended(None, f"the prediction process could not start: {exc}")
            return
        self.proc = proc
        self.started += 1
        log.info("live prediction: the prediction process runs (pid %d)", proc.pid)
        self._reader = asyncio.get_running_loop().create_task(self._read(proc))
        self._write()

    async def _read(self, proc: asyncio.subprocess.Process) -> None:
        source = proc.stdout
        assert source is not None  # piped
        try:
            while True:
                header = await source.readexactly(4)
                data = await source.readexactly(int.from_bytes(header, "big"))
                try:
                    self._dispatch(pickle.loads(data))
                except Exception:  # noqa: BLE001 - one bad outcome must not stop the reading
                    log.exception("live prediction: a message of the prediction process failed")
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        code = await proc.wait()
        how = f"exit code {code}"
        if code < 0:
            try:
                how = f"killed by {signal.Signals(-code).name}"
            except ValueError:
                how = f"killed by signal {-code}"
        self._ended(proc, self._stop_reason or f"the prediction process ended ({how})")

    def _dispatch(self, message: tuple) -> None:
        kind, sid = message[0], message[1]
        session = self.sessions.get(sid)
        if kind == "preloaded":
            preload = self._preloads.get(sid)  # by the model's path
            if preload is not None and not preload.done():
                preload.set_result(message[2])
        elif kind == "closed":
            future = self._closing.get(sid)
            if future is not None and not future.done():
                future.set_result(None)
        elif session is None:
            return
        elif kind == "outcome":
            session.record(message[2])
        elif kind == "unavailable":
            self.sessions.pop(sid, None)
            session.lost(message[2])
        elif kind == "ready":
            session.ready = True
        elif kind == "history":
            session.predictor.history_effects, session.predictor.history_frames = message[2:4]

    def _ended(self, proc: asyncio.subprocess.Process | None, reason: str) -> None:
        """The process is gone: its sessions run on without prediction (unless the server
        stopped it at its shutdown), and the next session with a model starts another."""
        if proc is not None and proc is not self.proc:
            return
        self.proc, self._spawning, self._reader = None, None, None
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self._outbox.clear()
        sessions, self.sessions = list(self.sessions.values()), {}
        for future in self._closing.values():
            if not future.done():
                future.set_result(None)
        for future in self._preloads.values():
            if not future.done():
                future.set_result(reason)
        if self._stopping:
            return
        if sessions:
            log.error("live prediction is off in %d session(s): %s", len(sessions), reason)
        for session in sessions:
            session.lost(reason)


def file_sha256(model: LiveModel) -> str:
    """The SHA-256 of the file a session's model was read from (`load_model` records it)."""
    if model.sha256 is None:
        raise ModelError("a session's model is one read from its file (load_for_session)")
    return model.sha256


def preload(path: str | Path) -> None:
    """Read the server's model (`serve --model`) before any session exists, then take the heap
    as it is out of the cyclic collector's passes (`gc.freeze`). Importing scikit-learn and
    skops adds some 220,000 objects that live as long as the process; a live session's buffer
    keeps its frames long enough for the collector to promote them, so full collections come
    every second or so, and each would walk those objects again: a quarter of a second on this
    machine, a third of a busy server's time and the worst of its prediction latency. Before
    any session, nothing frozen is a session's (whose cycles would then never be collected)."""
    try:
        cached_model(path)
    except ModelError:
        return  # the caller says why (serve fails at start); sessions are refused with it
    gc.collect()
    gc.freeze()


def load_for_session(
    path: str | Path, *, study_questions: list[dict], mode: str, sha256: str | None = None
) -> LiveModel:
    """The model file for a session, or ModelError saying why it does not fit; `sha256`: the
    file must still be the one a session was created with (a session rebuilt after a restart)."""
    model = cached_model(path)
    if sha256 is not None and model.sha256 != sha256:
        raise ModelError(
            f"{path}: the file changed since the session was created "
            f"(sha256 {model.sha256}, the session's model {sha256})"
        )
    model.check_fits(study_questions=study_questions, mode=mode)
    return model


def unavailable(path: str | Path, reason: str) -> Predictions:
    """What the console shows of a session whose model could not be loaded again."""
    return Predictions(model=Path(path).name, questions=[], unavailable=reason)


class SessionPrediction:
    """A session runner's side of live prediction (on the event loop): feeds the prediction
    process, records each outcome, keeps what the console shows, stores the predictions at
    prompts' openings."""

    def __init__(
        self,
        runner: SessionRunner,
        model: LiveModel,
        path: Path,
        *,
        process: PredictionProcess,
        history: Sequence[Path] = (),
        predicted: Collection[str] = (),
        history_effects: Sequence[dict] = (),
    ):
        self.runner = runner
        self.model = model
        self.path = Path(path)
        self.sha256 = file_sha256(model)
        self.process = process
        self.predictor = LivePredictor()
        self._spec = SessionSpec(
            path=str(self.path.resolve()),
            sha256=self.sha256,
            period_ns=PERIOD_NS,
            history=tuple(str(p) for p in history),
            predicted=tuple(sorted(predicted)),
            history_effects=tuple(history_effects),
        )
        self.latest: dict[str, LivePrediction] = {}
        self.marks: dict[str, PromptMark] = {}
        self.pauses: list[int] = []
        self._low = {q["id"]: set(q["low_ratings"]) for q in model.questions}
        self.ready = False  # the prediction process has the session open (its model read)
        rec = runner.recorder
        for question in model.question_ids:
            rec.add_channel(
                f"/prediction/{question}", "sean_together.LivePrediction", PREDICTION_SCHEMA
            )
        rec.add_channel(INPUTS_TOPIC, "sean_together.PredictionInputs", INPUTS_SCHEMA)

    def take(self) -> list:
        return self.predictor.take()

    def start(self) -> None:
        self.process.attach(self, self._spec)

    def finish(self, then: Callable[[], None]) -> None:
        """At the session's end: the prompts still waiting predicted and recorded, then
        `then()` (the recording completed), in a task."""
        self.process.finish(self.runner.id, then)

    async def stop(self) -> None:
        """At the server's shutdown, before the recording closes: the last outcomes recorded."""
        await self.process.close_session(self.runner.id)

    def lost(self, reason: str) -> None:
        """The prediction process is gone, or cannot read the model: the session runs on
        without prediction, and says so (as a rebuilt session whose model cannot be loaded
        again does): its event log, the server's log, the session API and the console."""
        runner = self.runner
        if runner.prediction is self:
            runner.prediction = None
        runner.prediction_off = unavailable(self.path, reason)
        log.error("session %s: live prediction is off: %s", runner.id, reason)
        if runner.ended:
            return
        try:
            runner.note(
                kind="prediction_unavailable",
                text=f"live prediction is off: {reason}",
                data={"path": self._spec.path, "sha256": self.sha256, "reason": reason},
            )
        except Exception:  # noqa: BLE001 - a storage fault; the session goes on all the same
            log.exception("session %s: noting that prediction is off failed", runner.id)

    # -- hooks of the runner ----------------------------------------------------------------

    def effect(self, effect: dict) -> None:
        self.predictor.effect(effect)
        self._mark(effect)

    def restore(self, effects: list[dict]) -> None:
        """The console's strip of a session rebuilt after a restart: its pauses and prompts
        (the engine's effects, replayed from the event log), the answers and the predictions
        stored at the prompts' openings."""
        for effect in effects:
            self._mark(effect)
        db, sid = self.runner.db, self.runner.id
        for answer in db.answers(session_id=sid):
            self.answered(answer.prompt_id, {answer.question_id: answer.rating})
        for row in db.prompt_predictions(session_id=sid):
            mark = self.marks.get(row.prompt_id)
            if mark is not None and row.question_id in self.model.question_ids:
                mark.predicted[row.question_id] = LivePrediction(
                    rating=row.rating,
                    p_low=row.p_low,
                    low=row.rating in self._low[row.question_id],
                    probabilities=json.loads(row.probabilities),
                    window_end=row.window_end_ns,
                    window_active=row.window_active_ns,
                )

    def _mark(self, effect: dict) -> None:
        if effect.get("kind") == "pause":
            self.pauses.append(int(effect["active"]))
            if effect.get("prompt"):
                pid = effect["prompt"]["id"]
                self.marks.setdefault(pid, PromptMark(prompt_id=pid, active=int(effect["active"])))

    def answered(self, prompt_id: str, ratings: dict[str, int]) -> None:
        mark = self.marks.get(prompt_id)
        if mark is not None:
            mark.answers.update(ratings)

    def snapshot(self) -> Predictions:
        return Predictions(
            model=self.path.name,
            questions=self.model.question_ids,
            latest=dict(self.latest),
            prompts=list(self.marks.values()),
            pauses=list(self.pauses),
        )

    # -- outcomes -----------------------------------------------------------------------------

    def record(self, outcome: Outcome) -> None:
        try:
            self.runner.settle()  # an earlier step's records first: the file keeps their order
            self._record(outcome)
        except Exception:  # noqa: BLE001 - recording a prediction must not stop the session
            log.exception("session %s: recording a prediction failed", self.runner.id)

    def _record(self, outcome: Outcome) -> None:
        runner = self.runner
        if runner.recorder.closed:
            return
        now = runner.clock.now()
        latency = now - outcome.end_wall
        rows = []
        for question, p in outcome.predictions.items():
            live = LivePrediction(
                rating=p.rating,
                p_low=p.p_low,
                low=p.low,
                probabilities={str(k): v for k, v in p.probabilities.items()},
                window_end=outcome.end_wall,
                window_active=outcome.end,
            )
            runner.recorder.write(
                f"/prediction/{question}",
                log_time=now,
                publish_time=outcome.end_wall,
                message={
                    "question": question,
                    "window_end": outcome.end_wall,
                    "window_active_s": outcome.end / 1e9,
                    "prompt_id": outcome.prompt_id,
                    "latency_ms": round(latency / 1e6, 3),
                    **p.as_dict(),
                },
            )
            if outcome.prompt_id is None:
                self.latest[question] = live
            else:
                mark = self.marks.get(outcome.prompt_id)
                if mark is not None:
                    mark.predicted[question] = live
                rows.append(
                    PredictionRow(
                        session_id=runner.id,
                        prompt_id=outcome.prompt_id,
                        question_id=question,
                        rating=p.rating,
                        p_low=p.p_low,
                        probabilities=json.dumps(live.probabilities),
                        window_end_ns=outcome.end_wall,
                        window_active_ns=outcome.end,
                        predicted_at_ns=now,
                        model_sha256=self.sha256,
                    )
                )
        if outcome.arrays is not None:
            runner.recorder.write(
                INPUTS_TOPIC,
                log_time=now,
                publish_time=outcome.end_wall,
                message={
                    "prompt_id": outcome.prompt_id,
                    "window_end": outcome.end_wall,
                    "window_active": outcome.end,
                    "arrays": encode_arrays(outcome.arrays),
                },
            )
        if rows:
            runner.db.add_prompt_predictions(rows=rows)


__all__ = [
    "LivePredictor",
    "ModelError",
    "PredictionProcess",
    "SessionPrediction",
    "cached_model",
    "load_for_session",
]
