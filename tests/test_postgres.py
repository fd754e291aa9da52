"""PostgreSQL support, for real: a server on a throwaway Debian postgresql cluster."""

from __future__ import annotations

import psycopg

from tests.wsclient import Client, answer_prompts


async def test_a_session_on_postgresql_stores_prompts_answers_and_events(server_factory, postgres):
    url = postgres.fresh_database("live_session")
    server = server_factory(extra_env={"SEAN_TOGETHER_DATABASE_URL": url})
    sid = server.api("POST", "/api/sessions", {"mode": "vr", "seed": 2**40})["id"]
    creds = server.api("GET", f"/api/sessions/{sid}/credentials")
    world = await Client.open(server.ws_url, role="world", token=creds["world_token"])
    server.api("POST", f"/api/sessions/{sid}/start")
    answered = await answer_prompts(world, 3)
    server.api("POST", f"/api/sessions/{sid}/end")
    assert not (server.data_dir / "sean-together.db").exists(), "SQLite was used instead"

    dsn = url.replace("postgresql+psycopg", "postgresql")
    with psycopg.connect(dsn) as conn:
        rows = conn.execute(
            "SELECT prompt_id, question_id, rating, received_at_ns FROM answer "
            "WHERE session_id = %s ORDER BY id",
            (sid,),
        ).fetchall()
        assert sorted({r[0] for r in rows}) == answered and len(rows) == 9
        assert all(r[3] > 1_700_000_000 * 10**9 for r in rows)  # nanoseconds fit (BIGINT)
        seed, status = conn.execute(
            "SELECT seed, status FROM session WHERE id = %s", (sid,)
        ).fetchone()
        assert (seed, status) == (2**40, "ended")
        seqs = [
            r[0]
            for r in conn.execute(
                "SELECT seq FROM event WHERE session_id = %s ORDER BY seq", (sid,)
            )
        ]
        assert seqs == list(range(len(seqs))) and len(seqs) > 5
    prompts = server.api("GET", f"/api/sessions/{sid}/prompts")
    assert [p["prompt_id"] for p in prompts if p["outcome"] == "answered"] == answered
