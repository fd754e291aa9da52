"""The simulator's world and answer model, without a network: geometry, behaviours, payloads,
ratings."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clients.simulator.rater import Rater
from clients.simulator.world import MAP_HEIGHT, MAP_WIDTH, World, static_map
from protocol.features import FACIAL_FEATURES
from protocol.messages import (
    FaceData,
    GazeData,
    GoalData,
    OccupancyData,
    ParticipantPoseData,
    PedestriansData,
    RobotPoseData,
)
from protocol.study import default_study

DT = 1 / 120
TASKS = default_study().tasks


def _start(world: World, index: int) -> None:
    task = TASKS[index]
    world.start_task(
        index, (task.start.x, task.start.y, task.start.yaw), (task.goal.x, task.goal.y)
    )


def _run(world: World, seconds: float, *, until_goal: bool = False) -> None:
    end = world.time + seconds
    while world.time < end - 1e-9:
        world.step(DT)
        if until_goal and world.goal_reached:
            return


@pytest.mark.parametrize("index", range(len(TASKS)))
def test_every_default_task_starts_and_ends_in_free_space_connected_by_a_path(index):
    task = TASKS[index]
    grid = static_map().robot_grid
    assert grid.is_passable(task.start.x, task.start.y)
    assert grid.is_passable(task.goal.x, task.goal.y)
    path = World(0).plan((task.start.x, task.start.y), (task.goal.x, task.goal.y))
    assert path is not None
    assert math.dist(path[-1], (task.goal.x, task.goal.y)) < 0.1


@pytest.mark.parametrize("index", range(len(TASKS)))
def test_nav_stack_reaches_every_default_goal_within_the_task_time_limit(index):
    world = World(index)
    _start(world, index)
    world.set_behaviour("nav_stack")
    _run(world, TASKS[index].max_duration_s, until_goal=True)
    assert world.goal_reached
    assert world.time < TASKS[index].max_duration_s
    assert world.distance_to_goal() <= 0.5


def test_spinning_keeps_the_robot_on_the_spot_and_turns_it():
    world = World(1)
    _start(world, 0)
    world.set_behaviour("spinning")
    x0, y0, yaw0 = world.rx, world.ry, world.ryaw
    _run(world, 0.5)
    assert abs(wrap(world.ryaw - yaw0)) > 0.2
    turned = 0.0
    for _ in range(int(20 / DT)):
        before = world.ryaw
        world.step(DT)
        turned += abs(wrap(world.ryaw - before))
    assert math.hypot(world.rx - x0, world.ry - y0) < 0.03
    assert turned > 10.0  # well over a full turn in 20 s


def test_spinning_after_driving_stops_within_a_few_centimetres_of_where_it_braked():
    world = World(2)
    _start(world, 0)
    world.set_behaviour("nav_stack")
    _run(world, 15)
    world.set_behaviour("spinning")
    _run(world, 0.5)  # brakes from cruise speed
    x0, y0 = world.rx, world.ry
    _run(world, 19.5)
    assert math.hypot(world.rx - x0, world.ry - y0) < 0.03


@pytest.mark.parametrize("index", range(len(TASKS)))
def test_wrong_way_increases_the_distance_to_the_goal(index):
    world = World(10 + index)
    _start(world, index)
    world.set_behaviour("nav_stack")
    _run(world, 20)
    before = world.distance_to_goal()
    world.set_behaviour("wrong_way")
    _run(world, 20)
    assert world.wrong_goal is not None
    assert world.distance_to_goal() > before + 2.0


def test_the_goal_counts_as_reached_only_while_the_robot_executes_nav_stack():
    world = World(3)
    _start(world, 2)
    world.set_behaviour("nav_stack")
    _run(world, 240, until_goal=True)
    assert world.goal_reached
    world.set_behaviour("spinning")
    assert not world.goal_reached


def test_every_payload_validates_against_its_wire_model():
    world = World(4)
    _start(world, 1)
    world.set_behaviour("nav_stack")
    _run(world, 3)
    RobotPoseData.model_validate(world.robot_pose())
    ParticipantPoseData.model_validate(world.participant_pose())
    peds = PedestriansData.model_validate(world.pedestrians())
    assert 3 <= len(peds.agents) <= 6
    GazeData.model_validate(world.gaze())
    face = FaceData.model_validate(world.face())
    assert len(face.values) == len(FACIAL_FEATURES) == 73
    grid = OccupancyData.model_validate(world.occupancy())
    assert len(grid.data) == grid.width * grid.height == MAP_WIDTH * MAP_HEIGHT
    assert set(grid.data) == {0, 100}
    goal = GoalData.model_validate(world.goal())
    assert (goal.x, goal.y) == (TASKS[1].goal.x, TASKS[1].goal.y)


def test_face_values_stay_in_their_plausible_ranges_and_blinks_close_the_eyes():
    world = World(5)
    _start(world, 0)
    world.set_behaviour("nav_stack")
    samples = []
    for i in range(int(30 / DT)):
        world.step(DT)
        if i % 2 == 0:
            samples.append(world.face()["values"])
    values = np.array(samples)
    col = {name: values[:, i] for i, name in enumerate(FACIAL_FEATURES)}
    assert np.all(np.abs(col["gaze_origin_mm_left_x"] - 32) < 5)
    assert np.all(np.abs(col["gaze_origin_mm_right_x"] + 32) < 5)
    for side in ("left", "right", "combined"):
        direction = np.stack([col[f"gaze_direction_normalized_{side}_{a}"] for a in "xyz"], axis=1)
        assert np.allclose(np.linalg.norm(direction, axis=1), 1.0, atol=1e-3)
        assert np.all(
            (col[f"pupil_diameter_mm_{side}"] >= 2) & (col[f"pupil_diameter_mm_{side}"] <= 5)
        )
        assert col[f"eye_openness_{side}"].min() < 0.2  # at least one blink in 30 s
        assert np.median(col[f"eye_openness_{side}"]) > 0.7
    unit = [
        i
        for i, name in enumerate(FACIAL_FEATURES)
        if not name.startswith(("gaze_origin_mm", "gaze_direction", "pupil_diameter"))
    ]
    assert len(unit) == 73 - 9 - 9 - 3
    assert values[:, unit].min() >= 0.0 and values[:, unit].max() <= 1.0
    lips = values[:, FACIAL_FEATURES.index("jaw_right") :]
    assert np.median(lips) < 0.1


def test_the_face_reacts_to_a_misbehaving_robot():
    def mean_features(behaviour: str) -> np.ndarray:
        rows = []
        for seed in range(2):
            world = World(seed)
            _start(world, 0)
            world.set_behaviour("nav_stack")
            _run(world, 8)
            world.set_behaviour(behaviour)
            for i in range(int(10 / DT)):
                world.step(DT)
                if i % 2 == 0:
                    rows.append(world.face()["values"])
        return np.mean(rows, axis=0)

    calm, spinning = mean_features("nav_stack"), mean_features("spinning")
    for name in (
        "eye_wide_left",
        "eye_frown_left",
        "mouth_ape_shape",
        "pupil_diameter_mm_combined",
    ):
        i = FACIAL_FEATURES.index(name)
        assert spinning[i] > calm[i], name


def test_the_participant_follows_within_three_metres_through_every_behaviour():
    world = World(6)
    worst = 0.0
    for index in range(len(TASKS)):
        _start(world, index)
        for behaviour, seconds in (
            ("nav_stack", 15),
            ("wrong_way", 20),
            ("nav_stack", 15),
            ("spinning", 20),
            ("nav_stack", 15),
        ):
            world.set_behaviour(behaviour)
            for _ in range(int(seconds / DT)):
                world.step(DT)
                worst = max(worst, math.hypot(world.px - world.rx, world.py - world.ry))
            if world.goal_reached:
                break
        assert not static_map().person_blocked[int(world.py / 0.1), int(world.px / 0.1)]
    assert worst < 3.0


def _trajectory(seed: int) -> list[tuple]:
    world = World(seed)
    out = []
    for index in (3, 2):
        _start(world, index)
        for behaviour in ("nav_stack", "wrong_way", "spinning"):
            world.set_behaviour(behaviour)
            for i in range(int(4 / DT)):
                world.step(DT)
                if i % 30 == 0:
                    out.append(
                        (
                            world.robot_pose(),
                            world.participant_pose(),
                            world.pedestrians(),
                            world.gaze(),
                            world.face(),
                        )
                    )
    return out


def test_the_same_seed_gives_identical_trajectories_and_another_seed_does_not():
    assert _trajectory(7) == _trajectory(7)
    assert _trajectory(7) != _trajectory(8)


def test_recent_behaviours_lists_the_active_seconds_shown_in_the_window():
    world = World(0)
    _start(world, 0)
    world.set_behaviour("nav_stack")
    _run(world, 10)
    world.set_behaviour("spinning")
    _run(world, 3)
    recent = world.recent_behaviours(8.0)
    assert [name for name, _ in recent] == ["nav_stack", "spinning"]
    assert recent[0][1] == pytest.approx(5.0, abs=0.02)
    assert recent[1][1] == pytest.approx(3.0, abs=0.02)
    world.hold(True)  # a real-world pause stops active time, not the world
    _run_total(world, 2.0)
    assert world.recent_behaviours(8.0) == recent


def _run_total(world: World, seconds: float) -> None:
    for _ in range(int(seconds / DT)):
        world.step(DT)


QUESTIONS = ("competence", "surprise", "intention")


def test_rater_rates_competence_after_nav_stack_clearly_above_after_spinning():
    rater = Rater(11)
    after_nav = [rater.rate(QUESTIONS, [("nav_stack", 8.0)], "before") for _ in range(400)]
    after_spin = [
        rater.rate(QUESTIONS, [("nav_stack", 2.0), ("spinning", 8.0)], "after") for _ in range(400)
    ]
    after_wrong = [rater.rate(QUESTIONS, [("wrong_way", 8.0)], "before") for _ in range(400)]

    def mean(rows, q):
        return float(np.mean([r[q] for r in rows]))

    assert mean(after_nav, "competence") > mean(after_spin, "competence") + 1.5
    assert mean(after_nav, "intention") > mean(after_wrong, "intention") + 1.0
    assert mean(after_spin, "surprise") > mean(after_nav, "surprise") + 1.5
    assert mean(after_nav, "competence") >= 3.8


def test_ratings_are_always_integers_from_1_to_5_for_every_question_asked():
    for seed in range(20):
        rater = Rater(seed)
        for recent in (
            [("nav_stack", 8.0)],
            [("spinning", 8.0)],
            [("wrong_way", 4.0), ("nav_stack", 4.0)],
            [],
            [("some_custom_behaviour", 8.0)],
        ):
            ratings = rater.rate(
                ("competence", "surprise", "intention", "comfort"), recent, "after"
            )
            assert set(ratings) == {"competence", "surprise", "intention", "comfort"}
            assert all(type(v) is int and 1 <= v <= 5 for v in ratings.values())


def test_raters_with_the_same_seed_answer_alike_and_people_differ():
    a, b = Rater(3), Rater(3)
    seq_a = [a.rate(QUESTIONS, [("spinning", 8.0)]) for _ in range(20)]
    seq_b = [b.rate(QUESTIONS, [("spinning", 8.0)]) for _ in range(20)]
    assert seq_a == seq_b
    assert len({round(Rater(s).bias["competence"], 6) for s in range(10)}) == 10


def test_think_time_is_a_few_seconds():
    rater = Rater(5)
    times = [rater.think_time() for _ in range(200)]
    assert 1.0 <= min(times) and max(times) <= 12.0
    assert 2.0 < float(np.median(times)) < 6.0


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
