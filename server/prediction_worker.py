"""The prediction process (docs/prediction.md, "In the server"): every predicting session's live
buffer and model, in a process of its own, so that windows, buffers and forests never share a
GIL with the server's event loop.

Run by the server as `python -m server.prediction_worker`, its stdin and stdout piped. Messages
both ways are length-prefixed pickles (`write_message`, `read_message`), between this package's
own two ends. In: `("open", session, spec)`, `("tick", now, {session: [entries]})` (an entry is a
batch of frames, a list, or an engine effect, a dict), `("close", session, now)`,
`("preload", path)`. Out: `("ready", session)`, `("unavailable", session, reason)`,
`("preloaded", path, None or why not)`,
`("history", session, effects, frames)`, `("outcome", session, Outcome)`, `("closed", session)`.
A reader thread takes the input off stdin as it comes (a model being read never stops the pipe
being drained); the main thread handles it in order. The process ends at the end of its input.
"""

from __future__ import annotations

import gc
import logging
import pickle
import queue
import signal
import struct
import sys
import threading
import time
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from storage.export.live import LiveBuffer
from storage.export.options import NS
from storage.export.timeline import Timeline
from storage.model import LiveModel, ModelError, Prediction, load_model

log = logging.getLogger("sean_together.prediction")

PERIOD_NS = 500_000_000  # 2 Hz of active time
MAX_BURST = 1  # a session that fell behind predicts the latest window only
DUTY = 0.5  # periodic windows take at most this share of a core (faster clocks: fewer windows)

_HEADER = struct.Struct(">I")
PICKLE_PROTOCOL = 5


def frame_message(message: Any) -> list[bytes]:
    """A message as written on the pipe: its length (4 bytes, big-endian) and its pickle."""
    data = pickle.dumps(message, protocol=PICKLE_PROTOCOL)
    return [_HEADER.pack(len(data)), data]


def write_message(out: IO[bytes], message: Any) -> None:
    out.writelines(frame_message(message))


def read_message(source: IO[bytes]) -> Any | None:
    """The next message, or None at the end of the input (a message cut short included)."""
    header = source.read(_HEADER.size)
    if len(header) < _HEADER.size:
        return None
    (size,) = _HEADER.unpack(header)
    data = source.read(size)
    if len(data) < size:
        return None
    return pickle.loads(data)


@dataclass(frozen=True)
class Outcome:
    """One window's predictions."""

    end: int  # active time
    end_wall: int
    prompt_id: str | None
    predictions: dict[str, Prediction]
    arrays: dict[str, np.ndarray] | None  # the window's features, at a prompt's opening


@dataclass(frozen=True)
class SessionSpec:
    """What the process needs to predict a session: its model file (with the SHA-256 the
    session was created with), and for a session rebuilt after a restart its earlier recording
    parts and the prompts whose prediction is stored already."""

    path: str
    sha256: str
    period_ns: int = PERIOD_NS
    history: tuple[str, ...] = ()
    predicted: tuple[str, ...] = field(default=())
    # The engine's effects before the restart, replayed from the event log by the hub (a part
    # cut short lost its last ones: the export takes them from the log too).
    history_effects: tuple[dict, ...] = ()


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


class SessionWindows:
    """A session's live buffer and model: its frames and effects fed in order, and every window
    that is due and complete by the loop's clock (`due(now)`) predicted."""

    def __init__(
        self,
        model: LiveModel,
        *,
        period_ns: int = PERIOD_NS,
        history: Sequence[Path] = (),
        predicted: Collection[str] = (),
        history_effects: Sequence[dict] = (),
    ):
        self.model = model
        self.buffer = LiveBuffer(model.options)
        self._period = period_ns
        self._next = period_ns  # the next periodic window's end, active time
        self._next_wall: tuple[object, int, int] | None = None  # (timeline, _next, its wall)
        self._prompts: list[tuple[str, int, int]] = []  # (id, active, due) still to predict
        self._rest_until = 0  # perf_counter_ns: no periodic window before (the duty cycle)
        self._history = list(history)
        self._history_effects = list(history_effects)
        self._predicted = set(predicted)
        self.history_effects = 0  # effects and frames read back from the earlier parts
        self.history_frames = 0

    def feed(self, entries: Sequence[list | dict]) -> None:
        """The session's entries since the last tick, in order: batches of frames (kind,
        publish time, the JSON bytes recorded of its data) and engine effects."""
        buffer = self.buffer
        for entry in entries:
            if isinstance(entry, dict):
                buffer.add_effect(entry)
                if entry.get("kind") == "pause" and entry.get("prompt"):
                    self._prompts.append(
                        (entry["prompt"]["id"], int(entry["active"]), int(entry["due"]))
                    )
                    self._hold()
            else:
                buffer.add_frames(entry)

    def _hold(self) -> None:
        """The buffer keeps the frames of the earliest prompt still waiting for its window: one
        opened before a restart, read back from the recording, may lie far behind the streams."""
        self.buffer.hold(min((active for _, active, _ in self._prompts), default=None))

    def read_history(self) -> None:
        """Feed the buffer the engine's effects before the restart (the timeline, replayed
        from the event log: `history_effects`) and what the earlier parts hold that a window
        can still reach: every state message and the frames of the last window's worth of
        active time, as the export reads them; queue the prompts opened before whose
        prediction was not stored."""
        if not self._history:
            return
        from storage.export.recording import STATE_KINDS, WINDOW_KINDS, Recording

        recording = Recording(self._history, lambda m: log.warning("live prediction: %s", m), "")
        try:
            effects = self._history_effects
            self.history_effects = len(effects)
            for effect in effects:
                self.buffer.add_effect(effect)
                prompt = effect.get("prompt") if effect.get("kind") == "pause" else None
                if prompt and prompt["id"] not in self._predicted:
                    self._prompts.append((prompt["id"], int(effect["active"]), int(effect["due"])))
            self._hold()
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

    def due(self, now: int, *, final: bool = False) -> list[Outcome]:
        """The outcomes of the windows due by `now` (the loop's clock) whose frames are all in;
        `final`: the session ends, every prompt still waiting is predicted with what there is."""
        outcomes: list[Outcome] = []
        buffer = self.buffer
        timeline = buffer.timeline
        if not timeline.segments:
            return outcomes
        for prompt in list(self._prompts):
            prompt_id, active, due = prompt
            if final or (due <= now and buffer.ready(due)):
                self._prompts.remove(prompt)
                try:
                    outcomes.append(self._emit(active, due, prompt_id)[0])
                finally:  # held while its window was made
                    self._hold()
        if final:
            return outcomes
        ready: list[tuple[int, int]] = []
        while len(ready) < 10_000:
            end_wall = self._wall_of_next(timeline)
            if end_wall < 0 or end_wall > now or not buffer.ready(end_wall):
                break
            ready.append((self._next, end_wall))
            self._next += self._period
        if time.perf_counter_ns() < self._rest_until:  # resting: these are left out
            return outcomes
        for end, end_wall in ready[-MAX_BURST:]:
            outcome, spent = self._emit(end, end_wall, None)
            outcomes.append(outcome)
            self._rest_until = time.perf_counter_ns() + round(spent * (1 - DUTY) / DUTY)
        return outcomes

    def _wall_of_next(self, timeline: Timeline) -> int:
        """The wall time of the next periodic window's end (-1: not in running time), worked
        out again only when the window or the timeline changes: most ticks find nothing due."""
        cached = self._next_wall
        if cached is None or cached[0] is not timeline or cached[1] != self._next:
            wall, seg = timeline.to_wall(np.array([self._next]))
            cached = self._next_wall = (timeline, self._next, int(wall[0]) if seg[0] >= 0 else -1)
        return cached[2]

    def _emit(self, end: int, end_wall: int, prompt_id: str | None) -> tuple[Outcome, int]:
        """One window's outcome, and the time it took (ns)."""
        started = time.perf_counter_ns()
        window = self.buffer.window(end, end_wall)
        predictions = self.model.predict(window)
        spent = time.perf_counter_ns() - started
        arrays = window if prompt_id is not None else None
        return Outcome(end, end_wall, prompt_id, predictions, arrays), spent


class Worker:
    """The process's main thread: the sessions, and the messages handled in order."""

    def __init__(self, out: IO[bytes]):
        self.out = out
        self.sessions: dict[str, SessionWindows] = {}

    def send(self, message: Any) -> None:
        write_message(self.out, message)

    def handle(self, message: tuple) -> None:
        kind = message[0]
        if kind == "tick":
            _, now, streams = message
            for sid, entries in streams.items():
                windows = self.sessions.get(sid)
                if windows is not None:
                    windows.feed(entries)
            for sid, windows in self.sessions.items():
                self._predict(sid, windows, now, final=False)
        elif kind == "open":
            self._open(message[1], message[2])
        elif kind == "close":
            _, sid, now = message
            windows = self.sessions.pop(sid, None)
            if windows is not None:
                self._predict(sid, windows, now, final=True)
            self.send(("closed", sid))
        elif kind == "preload":
            reason = None
            try:
                cached_model(message[1])
            except ModelError as exc:
                reason = str(exc)
            self._freeze()
            self.send(("preloaded", message[1], reason))
        else:
            log.error("prediction process: unknown message %r", kind)

    def _open(self, sid: str, spec: SessionSpec) -> None:
        try:
            model = cached_model(spec.path)
            if model.sha256 != spec.sha256:
                raise ModelError(
                    f"{spec.path}: the file changed since the session was created "
                    f"(sha256 {model.sha256}, the session's model {spec.sha256})"
                )
        except ModelError as exc:
            self.send(("unavailable", sid, str(exc)))
            return
        windows = SessionWindows(
            model,
            period_ns=spec.period_ns,
            history=[Path(p) for p in spec.history],
            predicted=spec.predicted,
            history_effects=spec.history_effects,
        )
        self._freeze()
        self.sessions[sid] = windows
        self.send(("ready", sid))
        if spec.history:
            try:
                windows.read_history()
            except Exception:  # noqa: BLE001 - the session predicts on with what comes next
                log.exception(
                    "live prediction: the recording before the restart cannot be read; windows "
                    "reaching back before it miss its frames"
                )
            self.send(("history", sid, windows.history_effects, windows.history_frames))

    def _predict(self, sid: str, windows: SessionWindows, now: int, *, final: bool) -> None:
        try:
            outcomes = windows.due(now, final=final)
        except Exception:  # noqa: BLE001 - a model fault must not end the session's prediction
            log.exception("session %s: live prediction failed", sid)
            return
        for outcome in outcomes:
            self.send(("outcome", sid, outcome))
        if outcomes:  # now, not after the other sessions' windows
            self.out.flush()

    def _freeze(self) -> None:
        """Take the heap as it is out of the cyclic collector's passes, while no session's
        objects are in it (whose cycles would then never be collected): the imports and the
        models, some 220,000 objects that live as long as the process (docs/prediction.md,
        "Cost")."""
        if not self.sessions:
            gc.collect()
            gc.freeze()


def _read_into(source: IO[bytes], inbox: queue.SimpleQueue) -> None:
    while True:
        message = read_message(source)
        inbox.put(message)
        if message is None:
            return


def main() -> int:
    logging.basicConfig(
        stream=sys.stderr,
        level=logging.INFO,
        format="%(asctime)s %(levelname)s prediction process: %(message)s",
    )
    # A Ctrl-C at the server's terminal reaches this process too: the server's shutdown ends it
    # (its input closed) once the sessions' last windows are made.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    source, out = sys.stdin.buffer, sys.stdout.buffer
    sys.stdin, sys.stdout = None, sys.stderr  # the pipes carry messages only
    worker = Worker(out)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    threading.Thread(target=_read_into, args=(source, inbox), name="stdin", daemon=True).start()
    # What reading a model file imports, now, while the reader drains the pipe: seconds that
    # the first session's windows would otherwise wait.
    try:
        import sklearn.ensemble  # noqa: F401
        import skops.io  # noqa: F401
    except ImportError:  # a model file cannot be read then; `load_model` says why
        pass
    worker._freeze()
    try:
        while (message := inbox.get()) is not None:
            worker.handle(message)
            out.flush()  # a tick's outcomes in one write, at once
    except BrokenPipeError:  # the server is gone
        pass
    return 0


if __name__ == "__main__":
    # Run as the module it is imported as, so that its outcomes pickle as
    # `server.prediction_worker.Outcome`, not `__main__.Outcome`.
    from server.prediction_worker import main as run

    sys.exit(run())
