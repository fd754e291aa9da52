"""The export reads the database the server wrote, whichever it is: a PostgreSQL-backed
session, for real (a throwaway cluster and a live server), whose recording lost its effects."""

from __future__ import annotations

import argparse

import numpy as np
import psycopg

from storage.cli import add_parsers
from storage.dataset import load_dataset
from storage.export import export_dataset
from storage.mcapfile import read_records
from tests.sessions import one_task_study, run_session


def fresh_database(postgres, name: str) -> str:
    """A database of its own in the shared cluster (other tests keep sessions in theirs)."""
    admin = postgres.url.replace("postgresql+psycopg", "postgresql").rsplit("/", 1)[0]
    with psycopg.connect(f"{admin}/postgres", autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}"')
        conn.execute(f'CREATE DATABASE "{name}"')
    return postgres.url.rsplit("/", 1)[0] + f"/{name}"


def drop_channel(path, topic: str) -> int:
    """Rewrite a recording without one channel (as if its messages were lost); how many went."""
    from mcap.writer import CompressionType, Writer

    scan, stream = read_records(path)
    tmp = path.with_name(path.name + ".tmp")
    dropped = 0
    with open(tmp, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile="sean-together", library="test")
        schemas, channels = {}, {}
        for channel, message in stream:
            if channel.topic == topic:
                dropped += 1
                continue
            if channel.id not in channels:
                schema = scan.schemas[channel.schema_id]
                if schema.id not in schemas:
                    schemas[schema.id] = writer.register_schema(
                        name=schema.name, encoding=schema.encoding, data=schema.data
                    )
                channels[channel.id] = writer.register_channel(
                    topic=channel.topic,
                    message_encoding=channel.message_encoding,
                    schema_id=schemas[schema.id],
                )
            writer.add_message(
                channels[channel.id],
                log_time=message.log_time,
                publish_time=message.publish_time,
                sequence=message.sequence,
                data=message.data,
            )
        writer.finish()
    tmp.replace(path)
    return dropped


async def test_a_postgresql_session_without_recorded_effects_exports_from_its_event_log(
    server_factory, postgres, tmp_path, monkeypatch, capsys
):
    url = fresh_database(postgres, "export_test")
    server = server_factory(time_scale=60.0, extra_env={"SEAN_TOGETHER_DATABASE_URL": url})
    study = server.api("POST", "/api/studies", text_body=one_task_study())
    sid = await run_session(server, study["id"])
    answered = [
        p for p in server.api("GET", f"/api/sessions/{sid}/prompts") if p["outcome"] == "answered"
    ]
    server.stop()
    data = server.data_dir
    db_file = data / "sean-together.db"
    assert not db_file.exists() and len(answered) >= 3

    warnings: list[str] = []
    report = export_dataset(
        data, tmp_path / "whole", database_url=url, progress=False, warn=warnings.append
    )
    assert report.samples == len(answered) and warnings == []
    whole = load_dataset(tmp_path / "whole")

    recording = data / "recordings" / f"{sid}.mcap"
    assert drop_channel(recording, "/protocol/effects") > 10
    warnings.clear()
    report = export_dataset(
        data, tmp_path / "rebuilt", database_url=url, progress=False, warn=warnings.append
    )
    assert report.samples == len(answered)
    assert warnings == [
        f"session {sid}: /protocol/effects not in the recording; pauses taken "
        f"from the database's event log instead"
    ]
    rebuilt = load_dataset(tmp_path / "rebuilt")
    assert rebuilt.features["robot_pose_mask"].any()
    for name, array in whole.features.items():  # the log replays to the same windows
        np.testing.assert_array_equal(rebuilt.features[name], array, err_msg=name)
    np.testing.assert_array_equal(rebuilt.labels["ratings"], whole.labels["ratings"])

    # The command line: the server's variable is the default, --database-url overrides it.
    parser = argparse.ArgumentParser()
    add_parsers(parser.add_subparsers(dest="command"))
    monkeypatch.setenv("SEAN_TOGETHER_DATABASE_URL", url)
    args = parser.parse_args(
        ["export", "--data-dir", str(data), "--out", str(tmp_path / "cli"), "--quiet"]
    )
    assert args.func(args) == 0
    assert f"exported {len(answered)} samples from 1 session" in capsys.readouterr().out
    monkeypatch.delenv("SEAN_TOGETHER_DATABASE_URL")
    args = parser.parse_args(
        ["export", "--data-dir", str(data), "--out", str(tmp_path / "sqlite"), "--quiet"]
    )
    assert args.func(args) == 2
    assert f"no database at {db_file}" in capsys.readouterr().err
    empty = fresh_database(postgres, "export_test_empty")
    args = parser.parse_args(
        [
            "export",
            "--data-dir",
            str(data),
            "--database-url",
            empty,
            "--out",
            str(tmp_path / "empty"),
            "--quiet",
        ]
    )
    assert args.func(args) == 2
    assert "holds no sean-together tables" in capsys.readouterr().err
    assert not db_file.exists()  # nothing was created where the server did not write
