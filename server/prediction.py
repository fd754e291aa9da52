"""Live prediction in a session (docs/prediction.md): the export's features of the last window of
active time, the live model's forest on them, at a steady rate, off the event loop.

The ingest path hands each message's frames over in one batch (`LivePredictor.frames`: one
append to a deque; each frame is its kind, publish time and the JSON bytes the recorder made of
it, nothing packed or parsed again); engine effects come through a queue. A worker thread owns
the session's `LiveBuffer`: every `TICK_S` it moves the batches into the buffer, and whenever a
window is due (every `PERIOD_NS` of active time, and at every prompt's opening) and its frames
are all in (`LiveBuffer.ready`), it computes the window's features and the model's predictions,
and it trims the buffer. Outcomes go back
to the event loop (`call_soon_threadsafe`), which records them on `/prediction/<question>`,
keeps the latest for the console, and stores the prediction at each prompt's opening next to its
answers.
"""

from __future__ import annotations

import asyncio
import base64
import gc
import json
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from protocol.messages import LivePrediction, Predictions, PromptMark
from protocol.study import RATING_MAX, RATING_MIN, RATINGS
from server.clock import Clock
from storage.db import PredictionRow
from storage.export.live import LiveBuffer
from storage.export.options import NS
from storage.export.timeline import Timeline
from storage.model import LiveModel, ModelError, Prediction, load_model

if TYPE_CHECKING:
    from server.runner import SessionRunner

log = logging.getLogger("sean_together.prediction")

PERIOD_NS = 500_000_000  # 2 Hz of active time
MAX_BURST = 1  # a worker that fell behind predicts the latest window only
DUTY = 0.5  # periodic windows take at most this share of a core (faster clocks: fewer windows)
# The worker wakes this often (real seconds) and takes everything queued since. It never waits
# on the queue itself: a waiting reader is woken by every put, thousands of thread switches a
# second that the event loop pays for in GIL hand-overs.
TICK_S = 0.02
_EFFECT, _STOP = "effect", "stop"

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


@dataclass(frozen=True)
class Outcome:
    """One window's predictions."""

    end: int  # active time
    end_wall: int
    prompt_id: str | None
    predictions: dict[str, Prediction]
    arrays: dict[str, np.ndarray] | None  # the window's features, at a prompt's opening


class LivePredictor:
    """The worker: a session's live buffer and model on a thread of its own."""

    def __init__(
        self,
        model: LiveModel,
        *,
        clock: Clock,
        deliver: Callable[[Outcome], None],
        period_ns: int = PERIOD_NS,
        history: Sequence[Path] = (),
        predicted: Collection[str] = (),
    ):
        """`history`: the recording parts of a session rebuilt after a restart, read (on the
        worker, before anything queued) for what a window can still reach; `predicted`: the
        prompts whose prediction is stored already."""
        self.model = model
        self.clock = clock
        self.buffer = LiveBuffer(model.options)
        self._deliver = deliver
        self._period = period_ns
        self._next = period_ns  # the next periodic window's end, active time
        self._next_wall: tuple[object, int, int] | None = None  # (timeline, _next, its wall)
        self._prompts: list[tuple[str, int, int]] = []  # (id, active, due) still to predict
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        # The loop's batches of frames: deque.append and popleft are atomic, so the loop takes
        # no lock and never waits (a SimpleQueue.put costs the loop more, per message).
        self._frames: deque[Sequence[tuple[str, int, bytes | None]]] = deque()
        self._thread = threading.Thread(target=self._run, name="live-prediction", daemon=True)
        self.skipped = 0  # periodic windows left out by a worker that fell behind
        self._rest_until = 0  # perf_counter_ns: no periodic window before (the duty cycle)
        self.failures = 0
        self.compute_ns: deque[int] = deque(maxlen=4096)
        self._history = list(history)
        self._predicted = set(predicted)
        self.history_effects = 0  # effects and frames read back from the earlier parts
        self.history_frames = 0

    # -- from the event loop --------------------------------------------------------------

    def frames(self, frames: Sequence[tuple[str, int, bytes | None]]) -> None:
        """A message's accepted frames: (stream kind, publish time, the JSON bytes recorded of
        its data). Bytes, not the frames' dicts: buffered for seconds, those would be walked by
        the cyclic collector generation after generation (docs/prediction.md, "Cost"). One
        append per message; the worker moves them into the buffer at its next tick."""
        self._frames.append(frames)

    def effect(self, effect: dict) -> None:
        self._inbox.put((_EFFECT, 0, effect))

    def start(self) -> None:
        # The worker gives the GIL up (numpy does, on every large array) and waits for it again
        # behind a busy event loop for up to the switch interval, which the server sets for all
        # of its threads at start (server/app.py).
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Predict the prompts still waiting with the frames there are, then end the thread."""
        if self._thread.is_alive():
            self._inbox.put((_STOP, 0, None))
            self._thread.join(timeout_s)

    # -- the worker thread ----------------------------------------------------------------

    def _run(self) -> None:
        if self._history:
            try:
                self._read_history()
            except Exception:  # noqa: BLE001 - the session predicts on with what comes next
                self.failures += 1
                log.exception(
                    "live prediction: the recording before the restart cannot be read; windows "
                    "reaching back before it miss its frames"
                )
        while True:
            time.sleep(TICK_S)
            items = []
            while True:
                try:
                    items.append(self._inbox.get_nowait())
                except queue.Empty:
                    break
            batches = self._frames
            while batches:
                self.buffer.add_frames(batches.popleft())
            stop = False
            for kind, _, data in items:
                if kind is _EFFECT:
                    self.buffer.add_effect(data)
                    if data.get("kind") == "pause" and data.get("prompt"):
                        self._prompts.append(
                            (data["prompt"]["id"], int(data["active"]), int(data["due"]))
                        )
                elif kind is _STOP:
                    stop = True
            try:
                self._due(final=stop)
            except Exception:  # noqa: BLE001 - a model fault must not end the session's worker
                self.failures += 1
                log.exception("live prediction failed")
            if stop:
                return

    def _read_history(self) -> None:
        """Feed the buffer what the earlier parts hold that a window can still reach: every
        effect (the timeline), every state message, and the frames of the last window's worth
        of active time, as the export reads them; queue the prompts opened there whose
        prediction was not stored."""
        from storage.export.recording import EFFECTS_TOPIC, STATE_KINDS, WINDOW_KINDS, Recording

        recording = Recording(self._history, lambda m: log.warning("live prediction: %s", m), "")
        try:
            found = recording.all_messages(EFFECTS_TOPIC)
            effects = [found.load(i) for i in range(len(found))]
            self.history_effects = len(effects)
            for effect in effects:
                self.buffer.add_effect(effect)
                prompt = effect.get("prompt") if effect.get("kind") == "pause" else None
                if prompt and prompt["id"] not in self._predicted:
                    self._prompts.append((prompt["id"], int(effect["active"]), int(effect["due"])))
            timeline = self.buffer.timeline
            if not timeline.segments:
                return
            last = max(int(e["active"]) for e in effects)
            self._next = max(self._next, (last // self._period + 1) * self._period)
            opt = self.model.options
            reach = round((opt.window_s + opt.tolerance_s) * NS) + opt.tolerance_ns
            earliest = min([last, *(active for _, active, _ in self._prompts)])
            wall, _ = timeline.to_wall(np.array([max(earliest - reach, 0)]))
            lo = int(wall[0]) if wall[0] >= 0 else timeline.segments[0].wall0
            # The recorded bytes as they are: what the loop would have handed over live.
            for kind in STATE_KINDS:
                found = recording.all_messages(kind)
                self.buffer.add_frames(
                    (kind, int(found.pub[i]), found.data(i)) for i in range(len(found))
                )
            for kind, found in recording.window(WINDOW_KINDS, lo, 2**62).items():
                self.buffer.add_frames(
                    (kind, int(found.pub[i]), found.data(i)) for i in range(len(found))
                )
                self.history_frames += len(found)
        finally:
            recording.close()

    def _due(self, *, final: bool) -> None:
        buffer = self.buffer
        timeline = buffer.timeline
        if not timeline.segments:
            return
        now = self.clock.now()
        for prompt in list(self._prompts):
            prompt_id, active, due = prompt
            if final or (due <= now and buffer.ready(due)):
                self._prompts.remove(prompt)
                self._emit(active, due, prompt_id)
        if final:
            return
        ready: list[tuple[int, int]] = []
        while len(ready) < 10_000:
            end_wall = self._wall_of_next(timeline)
            if end_wall < 0 or end_wall > now or not buffer.ready(end_wall):
                break
            ready.append((self._next, end_wall))
            self._next += self._period
        if time.perf_counter_ns() < self._rest_until:  # resting: these are left out
            self.skipped += len(ready)
            return
        self.skipped += max(0, len(ready) - MAX_BURST)
        for end, end_wall in ready[-MAX_BURST:]:
            spent = self._emit(end, end_wall, None)
            self._rest_until = time.perf_counter_ns() + round(spent * (1 - DUTY) / DUTY)

    def _wall_of_next(self, timeline: Timeline) -> int:
        """The wall time of the next periodic window's end (-1: not in running time), worked
        out again only when the window or the timeline changes: most ticks find nothing due."""
        cached = self._next_wall
        if cached is None or cached[0] is not timeline or cached[1] != self._next:
            wall, seg = timeline.to_wall(np.array([self._next]))
            cached = self._next_wall = (timeline, self._next, int(wall[0]) if seg[0] >= 0 else -1)
        return cached[2]

    def _emit(self, end: int, end_wall: int, prompt_id: str | None) -> int:
        """Predict one window and hand it over; the time it took (ns)."""
        started = time.perf_counter_ns()
        window = self.buffer.window(end, end_wall)
        predictions = self.model.predict(window)
        spent = time.perf_counter_ns() - started
        self.compute_ns.append(spent)
        self._deliver(
            Outcome(
                end, end_wall, prompt_id, predictions, window if prompt_id is not None else None
            )
        )
        return spent


def file_sha256(model: LiveModel) -> str:
    """The SHA-256 of the file a session's model was read from (`load_model` records it)."""
    if model.sha256 is None:
        raise ModelError("a session's model is one read from its file (load_for_session)")
    return model.sha256


_MODELS: dict[tuple[str, int, int], LiveModel] = {}  # by path, mtime and size
_MODELS_LOCK = threading.Lock()


def cached_model(path: str | Path) -> LiveModel:
    """A model file, read once per version of it (a forest takes seconds to read; sessions
    share it: predicting only reads it)."""
    path = Path(path).resolve()
    try:
        stat = path.stat()
    except OSError:
        raise ModelError(f"{path}: no such model file") from None
    key = (str(path), stat.st_mtime_ns, stat.st_size)
    with _MODELS_LOCK:
        model = _MODELS.get(key)
    if model is None:
        model = load_model(path)
        with _MODELS_LOCK:
            if len(_MODELS) >= 4:
                _MODELS.clear()
            _MODELS[key] = model
    return model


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
    """A session runner's side of live prediction (on the event loop): records each outcome,
    keeps what the console shows, stores the predictions at prompts' openings."""

    def __init__(
        self,
        runner: SessionRunner,
        model: LiveModel,
        path: Path,
        *,
        history: Sequence[Path] = (),
        predicted: Collection[str] = (),
    ):
        self.runner = runner
        self.model = model
        self.path = Path(path)
        self.sha256 = file_sha256(model)
        self._loop = asyncio.get_running_loop()
        self._outbox: queue.SimpleQueue = queue.SimpleQueue()
        self.predictor = LivePredictor(
            model,
            clock=runner.clock,
            deliver=self._from_worker,
            history=history,
            predicted=predicted,
        )
        self.latest: dict[str, LivePrediction] = {}
        self.marks: dict[str, PromptMark] = {}
        self.pauses: list[int] = []
        self.latencies: deque[int] = deque(maxlen=4096)  # window end to record, server clock
        self._low = {q["id"]: set(q["low_ratings"]) for q in model.questions}
        self.recorded = 0
        rec = runner.recorder
        for question in model.question_ids:
            rec.add_channel(
                f"/prediction/{question}", "sean_together.LivePrediction", PREDICTION_SCHEMA
            )
        rec.add_channel(INPUTS_TOPIC, "sean_together.PredictionInputs", INPUTS_SCHEMA)

    def start(self) -> None:
        self.predictor.start()

    def stop(self) -> None:
        """At the session's end, before the recording closes: the last outcomes recorded."""
        self.predictor.stop()
        self._drain()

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

    def _from_worker(self, outcome: Outcome) -> None:
        self._outbox.put(outcome)
        try:
            self._loop.call_soon_threadsafe(self._drain)
        except RuntimeError:  # the loop is closing: stop() drains what is left
            pass

    def _drain(self) -> None:
        while True:
            try:
                outcome = self._outbox.get_nowait()
            except queue.Empty:
                return
            try:
                self._record(outcome)
            except Exception:  # noqa: BLE001 - recording a prediction must not stop the session
                log.exception("session %s: recording a prediction failed", self.runner.id)

    def _record(self, outcome: Outcome) -> None:
        runner = self.runner
        if runner.recorder.closed:
            return
        now = runner.clock.now()
        latency = now - outcome.end_wall
        self.latencies.append(latency)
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
            self.recorded += 1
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


__all__ = ["LivePredictor", "ModelError", "SessionPrediction", "load_for_session"]
