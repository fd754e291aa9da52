"""Atomic steps for real (issue 10): PostgreSQL stopped while a prompt is open, then started.

The answer sent during the outage gets an `internal` error on a connection that stays open (it
used to drop the connection, and the resent answer was then refused because the engine had moved
on); once PostgreSQL is back, the resent answer is taken, once."""

from __future__ import annotations

import psycopg
import pytest

from tests.pg import PostgresCluster, _bin
from tests.wsclient import RATINGS, Client, now_ns


class StoppableCluster(PostgresCluster):
    """A cluster of this test's own (the shared one must not go down under other tests)."""

    def halt(self) -> None:
        self._run(_bin("pg_ctl"), "-D", str(self.dir / "data"), "-m", "immediate", "-w", "stop")

    def resume(self) -> None:
        self._run(
            _bin("pg_ctl"),
            "-D",
            str(self.dir / "data"),
            "-l",
            str(self.dir / "log"),
            "-w",
            "-o",
            f"-p {self.port} -k {self.dir} -c listen_addresses=127.0.0.1 -c fsync=off",
            "start",
        )


@pytest.fixture
def cluster():
    cluster = StoppableCluster().start()
    yield cluster
    cluster.stop()


async def test_an_answer_during_a_postgresql_outage_is_refused_and_taken_once_it_is_back(
    server_factory, cluster
):
    server = server_factory(extra_env={"SEAN_TOGETHER_DATABASE_URL": cluster.url})
    sid = server.api("POST", "/api/sessions", {"mode": "vr", "seed": 3})["id"]
    creds = server.api("GET", f"/api/sessions/{sid}/credentials")
    world = await Client.open(server.ws_url, role="world", token=creds["world_token"])
    server.api("POST", f"/api/sessions/{sid}/start")
    prompt = (await world.expect("pause", 20))["prompt"]
    answer = {
        "type": "answer",
        "prompt_id": prompt["id"],
        "ratings": RATINGS,
        "tapped_at": now_ns(),
    }

    cluster.halt()
    await world.send(answer)
    error = await world.expect("error", 20)
    assert (error["code"], error["ref"]) == ("internal", "answer"), error
    await world.send({"type": "ping", "id": 1, "t0": 0})
    await world.expect("pong")  # the connection lives on
    cluster.resume()

    await world.send(answer)
    ack = await world.expect("answer_ack", 20, prompt_id=prompt["id"])  # first, then the close
    assert ack["duplicate"] is False
    closed = await world.expect("prompt_closed")
    assert (closed["prompt_id"], closed["outcome"]) == (prompt["id"], "answered")
    prompts = server.api("GET", f"/api/sessions/{sid}/prompts")
    assert prompts[0]["outcome"] == "answered" and len(prompts[0]["answers"]) == 3
    with psycopg.connect(cluster.url.replace("postgresql+psycopg", "postgresql")) as conn:
        kinds = [
            r[0]
            for r in conn.execute(
                "SELECT kind FROM event WHERE session_id = %s ORDER BY seq", (sid,)
            )
        ]
    assert kinds.count("answer") == 1
    assert f"session {sid}: the commit of answer" in server.log()  # the failure is logged
