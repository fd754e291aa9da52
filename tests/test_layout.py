"""The data folder's layout (storage/layout.py): recording parts in order, and a reader that
never creates the database it did not find."""

from __future__ import annotations

import pytest

from storage.layout import DatabaseNotFound, DataLayout, part_of


def test_recording_parts_are_found_in_order_and_the_next_part_follows_them(tmp_path):
    layout = DataLayout(tmp_path)
    assert layout.recording_parts("se_a") == [] and layout.recordings() == []
    assert layout.next_recording_part("se_a") == tmp_path / "recordings" / "se_a.mcap"
    layout.recordings_dir.mkdir()
    for name in (
        "se_a.mcap",
        "se_a.10.mcap",
        "se_a.2.mcap",
        "se_a.1.mcap",
        "se_ab.mcap",
        "se_a.mcap.damaged",
        "se_a.x.mcap",
        "se_a.01.mcap",
    ):
        (layout.recordings_dir / name).write_bytes(b"")
    assert [p.name for p in layout.recording_parts("se_a")] == [
        "se_a.mcap",
        "se_a.1.mcap",
        "se_a.2.mcap",
        "se_a.10.mcap",
    ]
    assert layout.next_recording_part("se_a").name == "se_a.3.mcap"
    assert layout.next_recording_part("se_b").name == "se_b.mcap"
    assert "se_a.mcap.damaged" not in [p.name for p in layout.recordings()]
    assert part_of(layout.recording_part("se_a", 7)) == ("se_a", 7)
    assert part_of(tmp_path / "se_a.mcap") == ("se_a", 0) and part_of(tmp_path / "x.db") is None
    with pytest.raises(ValueError):
        layout.recording_part("se_a", -1)


def test_a_reader_gets_an_error_not_a_new_database(tmp_path):
    layout = DataLayout(tmp_path / "data")
    assert layout.url == f"sqlite:///{tmp_path / 'data' / 'sean-together.db'}"
    with pytest.raises(DatabaseNotFound, match="no database at"):
        layout.open_database(create=False)
    assert not layout.database_file.exists()
    # A file that is not ours (or an empty PostgreSQL database): no tables made in it.
    (tmp_path / "data").mkdir()
    other = DataLayout(tmp_path / "data", f"sqlite:///{tmp_path / 'other.db'}")
    import sqlite3

    sqlite3.connect(tmp_path / "other.db").close()
    with pytest.raises(DatabaseNotFound, match="holds no sean-together tables"):
        other.open_database(create=False)
    with sqlite3.connect(tmp_path / "other.db") as conn:
        assert conn.execute("SELECT name FROM sqlite_master").fetchall() == []
    layout.open_database().close()  # the server creates it
    db = layout.open_database(create=False)
    assert db.list_sessions() == []
    db.close()
    with pytest.raises(ValueError):
        DataLayout(tmp_path, "  ")
