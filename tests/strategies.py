"""Hypothesis strategies: valid studies, and a driver that runs an engine through random
sessions."""

from __future__ import annotations

from hypothesis import strategies as st

from protocol.study import Study

S = 1_000_000_000


@st.composite
def studies(draw) -> Study:
    n = draw(st.integers(min_value=1, max_value=4))
    names = [f"b{i}" for i in range(n)]
    before = draw(st.sampled_from([0.5, 1.0, 2.5, 4.0]))
    after = draw(st.sampled_from([0.5, 1.0, 3.0, 8.0]))
    min_target = before + after + 0.25
    durations = {name: draw(st.sampled_from([0.0, 0.75, 5.0, 17.5])) + min_target for name in names}
    transitions: dict[str, list[dict]] = {}
    # A ring keeps every behaviour reachable; extra edges vary the table.
    for i, name in enumerate(names):
        targets = {names[(i + 1) % n]} if n > 1 else set()
        targets |= set(draw(st.lists(st.sampled_from(names), max_size=2)))
        targets.discard(name) if n > 1 else None
        if n == 1 and draw(st.booleans()):
            targets = {name}
        transitions[name] = [
            {"to": t, "weight": draw(st.sampled_from([0.5, 1.0, 3.0]))} for t in sorted(targets)
        ]
    if n > 1 and draw(st.booleans()):
        transitions[names[-1]] = []  # a final behaviour that holds until the task ends
    tasks = [
        {
            "name": f"t{i}",
            "start": {"x": 0, "y": 0},
            "goal": {"x": 1, "y": 1},
            "max_duration_s": draw(st.sampled_from([10.0, 45.0, 120.0, 301.5])),
        }
        for i in range(draw(st.integers(min_value=1, max_value=3)))
    ]
    return Study.model_validate(
        {
            "name": "generated",
            "first_behaviour": names[0],
            "advance": draw(st.sampled_from(["auto", "manual"])),
            "behaviours": {k: {"duration_s": v} for k, v in durations.items()},
            "transitions": transitions,
            "pauses": {"before_s": before, "after_s": after},
            "prompt": {"timeout_s": draw(st.sampled_from([0.0, 0.0, 5.0]))},
            "questions": [
                {"id": "q1", "text": "?", "anchors": list("abcde"), "low_ratings": [1, 2]},
                {"id": "q2", "text": "?", "anchors": list("abcde"), "low_ratings": [4, 5]},
            ],
            "tasks": tasks,
        }
    )
