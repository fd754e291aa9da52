"""An answer's path in-process: from the parsed message to its `answer_ack` leaving, and after.

The server's own runners, database (SQLite, WAL) and recorders on a manual clock, in one process
and one event loop; the clients are connections whose `push` takes what the runner sends, as a
socket that sends at once does (server/ws.py `Socket.push`). Each session runs in real mode with a
world, a phone and a console. Measured per answer, in microseconds of wall time:

  to ack      SessionRunner.answer called -> its answer_ack taken from the phone's outbox
  whole call  SessionRunner.answer called -> returned
  ten         ten sessions' answers in one loop turn (as one read of ten sockets): the first
              answer -> the tenth answer_ack

`--also CHECKOUT` runs the same in a child process on another source tree (its server, this
script), in alternating order with this tree, `--rounds` times: the ratio this / that is the
median of the rounds' ratios. The server process's own figures are bench/prompt_latency.py's.

Run: .venv/bin/python bench/answer_path.py [--answers 300] [--rounds 3] [--also ../main]
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from clients.simulator.load import fast_switching_study
from protocol.engine import StartSession, Tick
from protocol.messages import AnswerMsg, Role
from server.auth import ExperimenterAuth, Tokens
from server.clock import ManualClock
from server.hub import Hub
from server.runner import Connection
from server.settings import Settings
from storage.db import Database

TOGETHER = 10


class Client:
    """A connection whose pushes are taken at once; notes when an answer_ack leaves."""

    def __init__(self, runner, role: Role):
        self.conn = Connection(role=role, session_id=runner.id, name="bench", close=self._close)
        self.conn.push = self._take
        self.conn.wake = self._take
        self.acked_at: int | None = None

    def _take(self) -> None:
        outbox = self.conn.outbox
        while outbox:
            item = outbox.popleft()
            text = item() if callable(item) else item
            if isinstance(text, str) and text.startswith('{"type":"answer_ack"'):
                self.acked_at = time.perf_counter_ns()

    def _close(self, code: int, reason: str) -> None:
        pass


async def measure(answers: int) -> dict[str, list[float]]:
    sys.setswitchinterval(1e-4)  # as the server sets it (server/app.py)
    tmp = Path(tempfile.mkdtemp())
    clock = ManualClock()
    db = Database(f"sqlite:///{tmp / 'sean-together.db'}")
    hub = Hub(
        settings=Settings(data_dir=tmp),
        db=db,
        clock=clock,
        auth=ExperimenterAuth("unused"),
        tokens=Tokens(b"k" * 32),
    )
    study_id, _ = hub.add_study(fast_switching_study())
    sessions = []
    for _ in range(TOGETHER):
        runner = hub.create_session(study_id=study_id, mode="real", participant_code=None, seed=3)
        phone = Client(runner, Role.PHONE)
        for client in (Client(runner, Role.WORLD), phone, Client(runner, Role.CONSOLE)):
            runner.attach(client.conn)
        runner.apply(StartSession(at=clock.now()))
        sessions.append((runner, phone))
    gc.collect()
    gc.freeze()  # as the server does after startup

    async def open_prompts(runners) -> None:
        while True:
            waiting = [r for r in runners if r.state.prompt is None]
            if not waiting:
                return
            clock.jump_to(max(clock.now(), min(r.core.next_deadline() for r in waiting)))
            for r in waiting:
                r.apply(Tick(at=clock.now()))
            await asyncio.sleep(0)

    def answer(runner, phone: Client) -> None:
        prompt = runner.state.prompt
        msg = AnswerMsg(
            prompt_id=prompt.id,
            tapped_at=clock.now(),
            ratings={q: 3 for q in prompt.questions},
        )
        runner.answer(phone.conn, msg)

    out: dict[str, list[float]] = {"to ack": [], "whole call": [], "ten": []}
    runner, phone = sessions[0]
    for _ in range(answers):
        await open_prompts([runner])
        await asyncio.sleep(0.001)  # the recorder's writer thread takes the last step's records
        t0 = time.perf_counter_ns()
        answer(runner, phone)
        t1 = time.perf_counter_ns()
        out["to ack"].append((phone.acked_at - t0) / 1e3)
        out["whole call"].append((t1 - t0) / 1e3)
        await asyncio.sleep(0)
    for _ in range(max(1, answers // TOGETHER)):
        await open_prompts([r for r, _ in sessions])
        await asyncio.sleep(0.001)
        t0 = time.perf_counter_ns()
        for r, p in sessions:
            answer(r, p)
        out["ten"].append((sessions[-1][1].acked_at - t0) / 1e3)
        await asyncio.sleep(0)
    for r, _ in sessions:
        await r.shutdown()
    db.close()
    return out


def run_here(answers: int) -> dict[str, list[float]]:
    return asyncio.run(measure(answers))


def run_in(checkout: Path, answers: int) -> dict[str, list[float]]:
    """This script on another source tree's server, in a child process."""
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    done = subprocess.run(
        [sys.executable, __file__, "--child", str(answers)],
        cwd=checkout,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(done.stdout.splitlines()[-1])


def p90(values: list[float]) -> float:
    return sorted(values)[int(0.9 * (len(values) - 1))]


def main() -> int:
    if len(sys.argv) > 2 and sys.argv[1] == "--child":
        print(json.dumps(run_here(int(sys.argv[2]))))
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--answers", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--also", type=Path, default=None, metavar="CHECKOUT")
    args = parser.parse_args()
    here = Path(__file__).resolve().parent.parent
    targets = [("this tree", here)] + ([("also", args.also.resolve())] if args.also else [])
    print(f"{args.answers} answers, then {TOGETHER} sessions answered together; us, wall")
    ratios: list[tuple[float, float, float]] = []
    for n in range(args.rounds):
        results = {}
        for name, tree in targets if n % 2 == 0 else targets[::-1]:
            results[name] = run_in(tree, args.answers)
        print(f"round {n + 1} (load average {os.getloadavg()[0]:.1f})")
        for name, tree in targets:
            r = results[name]
            print(
                f"  {name} ({tree}): "
                + "; ".join(
                    f"{k} median {statistics.median(v):.0f}, p90 {p90(v):.0f}" for k, v in r.items()
                )
            )
        if args.also:
            mine, base = results["this tree"], results["also"]
            a, w, t = (
                statistics.median(mine[k]) / statistics.median(base[k])
                for k in ("to ack", "whole call", "ten")
            )
            ratios.append(ratio := (a, w, t))
            print(
                f"  this / also at the median: to ack {ratio[0]:.2f}, whole call {ratio[1]:.2f}, "
                f"ten {ratio[2]:.2f}"
            )
    if ratios:
        a, w, t = (statistics.median(r[i] for r in ratios) for i in range(3))
        print(
            f"median over {args.rounds} rounds, this / also: to ack {a:.2f}, whole call {w:.2f}, "
            f"ten {t:.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
