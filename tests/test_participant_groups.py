"""The export and the baseline group samples by participant id, the person, not by the free-text
participant code (docs/dataset.md): a second session of one person shares the id; two people
typed with the same code have two."""

from __future__ import annotations

from storage.baseline import participant_groups
from tests.test_export import STATE, Pause, build_session, export, moving_world

# (session, code, participant): Anna twice, Ben also typed P07, and Cleo.
SESSIONS = [
    ("se_a1", "P07", "pa_anna"),
    ("se_a2", "P07", "pa_anna"),
    ("se_b1", "P07", "pa_ben"),
    ("se_c1", "P08", "pa_cleo"),
]


def test_samples_are_grouped_by_participant_id_and_the_code_is_a_label(tmp_path):
    data = tmp_path / "data"
    for sid, code, pid in SESSIONS:
        build_session(
            data,
            pauses=[Pause(9.0, 1.0)],
            end_s=10.0,
            streams=moving_world(),
            state=STATE,
            sid=sid,
            code=code,
            participant_id=pid,
        )
    ds, _, _ = export(data, tmp_path / "out")
    assert len(ds) == 4

    manifest = ds.manifest
    assert manifest["counts"]["participants"] == 3
    assert manifest["participants"] == [
        {"participant_id": "pa_anna", "participant_code": "P07", "sessions": ["se_a1", "se_a2"]},
        {"participant_id": "pa_ben", "participant_code": "P07", "sessions": ["se_b1"]},
        {"participant_id": "pa_cleo", "participant_code": "P08", "sessions": ["se_c1"]},
    ]
    of_session = dict(zip(ds.meta["session_id"].tolist(), ds.meta["participant_id"].tolist()))
    assert of_session == {sid: pid for sid, _, pid in SESSIONS}

    # The baseline's folds: one per person; Anna's two sessions are held out together.
    groups, note = participant_groups(ds)
    assert note == ""
    group_of = dict(zip(ds.meta["session_id"].tolist(), groups.tolist()))
    assert group_of["se_a1"] == group_of["se_a2"]
    assert len({group_of["se_a1"], group_of["se_b1"], group_of["se_c1"]}) == 3
    # By the code, Anna and Ben would be one participant: what the default avoids.
    by_code, _ = participant_groups(ds, "code")
    assert sorted(set(by_code.tolist())) == ["P07", "P08"]
