"""The ROS adapter's pure core: behaviours, pauses, the light and goal_reached, no ROS at all."""

from __future__ import annotations

import math

import pytest

from clients.ros_adapter.executor import (
    ZERO,
    Executor,
    Fault,
    Pose2D,
    ReportGoalReached,
    SendGoal,
    SetLight,
    StatusChanged,
    UnknownBehaviours,
    Velocity,
    check_behaviours,
    wrong_way_goal,
)
from clients.ros_adapter.params import Execution, ParamsError, parse_params

START, GOAL = Pose2D(0.0, 0.0, 0.0), Pose2D(10.0, 0.0)


def of(effects, kind):
    return [e for e in effects if isinstance(e, kind)]


def running(behaviour="nav_stack", params_text="") -> Executor:
    ex = Executor(parse_params(params_text))
    ex.pose_update(START)
    ex.task_started(0, START, GOAL, now=0.0)
    ex.behaviour_changed(0, behaviour, now=0.0)
    return ex


def test_the_robot_holds_with_a_red_light_before_the_first_task():
    ex = Executor(parse_params(""))
    effects = ex.catch_up(in_task=False, paused=False, now=0.0)
    assert effects[0] == ZERO and SetLight(red=True) in effects
    assert ex.stack_velocity(Velocity(0.3, 0.1), now=0.1) == []
    assert ex.tick(0.2) == [ZERO]  # the hold is repeated at hold_rate_hz (10 Hz)
    assert ex.tick(0.25) == []
    assert ex.status().light == "red" and ex.status().task_index == -1


def test_nav_stack_sends_the_task_goal_and_passes_the_stack_through():
    ex = Executor(parse_params(""))
    ex.task_started(0, START, GOAL, now=0.0)
    effects = ex.behaviour_changed(0, "nav_stack", now=0.0)
    assert of(effects, SendGoal) == [SendGoal(GOAL)]
    assert SetLight(red=False) in effects
    assert of(effects, StatusChanged)[-1].status.behaviour == "nav_stack"
    assert ex.stack_velocity(Velocity(0.3, -0.2), now=0.1) == [Velocity(0.3, -0.2)]
    assert ex.status().light == "green"


def test_a_silent_stack_expires_into_one_zero():
    ex = running()
    ex.stack_velocity(Velocity(0.3, 0.0), now=1.0)
    assert ex.tick(1.2) == []
    assert ex.tick(1.5) == [ZERO]  # stack_timeout_s = 0.5
    assert ex.tick(2.5) == []  # once, not a stream of zeros over the stack


def test_spinning_rotates_in_place_and_ignores_the_stack():
    ex = running("spinning")
    assert ex.stack_velocity(Velocity(0.3, 0.0), now=0.1) == []
    assert ex.tick(0.2) == [Velocity(0.0, 0.8)]
    assert ex.tick(0.21) == []  # at the control rate, 20 Hz
    assert ex.tick(0.25) == [Velocity(0.0, 0.8)]


def test_wrong_way_mirrors_the_goal_through_the_robot():
    ex = Executor(parse_params(""))
    ex.task_started(0, START, GOAL, now=0.0)
    ex.pose_update(Pose2D(2.0, 1.0))
    (goal,) = of(ex.behaviour_changed(0, "wrong_way", now=0.0), SendGoal)
    # Away from (10, 0) as seen from (2, 1), as far as the goal is but capped at 5 m.
    away = math.atan2(1.0, -8.0)
    assert goal.pose.x == pytest.approx(2.0 + 5.0 * math.cos(away))
    assert goal.pose.y == pytest.approx(1.0 + 5.0 * math.sin(away))
    assert GOAL.distance_to(goal.pose) > GOAL.distance_to(Pose2D(2.0, 1.0))
    assert ex.stack_velocity(Velocity(0.2, 0.5), now=0.1) == [Velocity(0.2, 0.5)]


def test_wrong_way_per_task_goals_and_a_fixed_distance():
    params = parse_params(
        '[wrong_way]\nrule = "per_task"\ngoals = [{x = 1.0, y = 2.0}, {x = 3.0, y = 4.0}]\n'
    )
    assert wrong_way_goal(params, 1, START, GOAL) == Pose2D(3.0, 4.0)
    assert wrong_way_goal(params, 2, START, GOAL) == Pose2D(1.0, 2.0)
    fixed = parse_params("[wrong_way]\ndistance_m = 2.0\n")
    assert wrong_way_goal(fixed, 0, START, GOAL) == Pose2D(-2.0, 0.0, math.pi)
    at_goal = wrong_way_goal(fixed, 0, Pose2D(10.0, 0.0, math.pi / 2), GOAL)
    assert (at_goal.x, at_goal.y) == pytest.approx((10.0, -2.0))  # behind the robot


def test_the_stack_goal_is_there_to_send_again_only_while_the_stack_drives():
    ex = running("wrong_way")
    (sent,) = of(ex.stack_goal(), SendGoal)
    assert sent.pose.x < 0  # the wrong goal, as sent at the switch
    ex.behaviour_changed(0, "spinning", now=1.0)
    assert ex.stack_goal() == []
    assert of(ex.behaviour_changed(0, "nav_stack", now=2.0), SendGoal) == ex.stack_goal()


def test_back_to_nav_stack_after_wrong_way_sends_the_real_goal_again():
    ex = running("wrong_way")
    assert of(ex.behaviour_changed(0, "nav_stack", now=1.0), SendGoal) == [SendGoal(GOAL)]


def test_pause_stops_at_once_blocks_the_stack_and_resume_goes_on():
    ex = running()
    ex.stack_velocity(Velocity(0.3, 0.0), now=0.1)
    effects = ex.pause(now=0.2)
    assert effects[0] == ZERO, "the zero velocity is the first thing out"
    assert SetLight(red=True) in effects and of(effects, StatusChanged)[0].status.paused
    assert ex.stack_velocity(Velocity(0.3, 0.0), now=0.25) == []
    assert ex.tick(0.31) == [ZERO]
    effects = ex.resume(now=1.0)
    assert SetLight(red=False) in effects
    assert of(effects, SendGoal) == [SendGoal(GOAL)]  # in case the stack gave up during the pause
    assert ex.stack_velocity(Velocity(0.3, 0.0), now=1.1) == [Velocity(0.3, 0.0)]


def test_resume_can_leave_the_stacks_goal_alone():
    ex = running(params_text="[goal]\nresend_on_resume = false\n")
    ex.pause(now=0.1)
    assert of(ex.resume(now=0.2), SendGoal) == []
    assert of(ex.resume(now=0.3), SendGoal) == []  # a resume without a pause sends nothing


def test_a_pause_while_spinning_stops_the_spin_and_resume_restarts_it():
    ex = running("spinning")
    assert ex.pause(now=0.1)[0] == ZERO
    assert ex.tick(0.2) == [ZERO]
    assert ex.resume(now=0.3)[0] == Velocity(0.0, 0.8)


def test_goal_reached_once_within_the_tolerance_and_not_while_paused():
    ex = running()
    assert ex.pose_update(Pose2D(8.7, 0.0)) == []
    ex.pause(now=1.0)
    assert ex.pose_update(Pose2D(8.9, 0.0)) == []  # 1.1 m, but the robot stands in a pause
    assert of(ex.resume(now=2.0), ReportGoalReached) == [ReportGoalReached(0)]
    assert ex.pose_update(Pose2D(9.5, 0.0)) == []  # once per task
    ex.task_ended(0, now=3.0)
    ex.task_started(1, GOAL, START, now=3.0)
    ex.behaviour_changed(1, "nav_stack", now=3.0)
    assert ex.pose_update(Pose2D(1.3, 0.0)) == []
    assert ex.pose_update(Pose2D(1.2, 0.0)) == [ReportGoalReached(1)]


def test_an_unknown_behaviour_is_a_fault_and_the_robot_holds():
    ex = running()
    effects = ex.behaviour_changed(0, "moonwalk", now=1.0)
    assert "moonwalk" in of(effects, Fault)[0].message
    assert ZERO in effects and SetLight(red=True) in effects
    assert ex.stack_velocity(Velocity(0.3, 0.0), now=1.1) == []
    assert ex.status().behaviour == "moonwalk" and ex.status().light == "red"


def test_check_behaviours_names_what_the_parameters_lack():
    params = parse_params("")
    check_behaviours(params, ["nav_stack", "spinning", "wrong_way"])
    with pytest.raises(UnknownBehaviours, match="'moonwalk'"):
        check_behaviours(params, ["nav_stack", "moonwalk"])
    mapped = parse_params('[behaviours]\nmoonwalk = "spin"\nnav_stack = "navigate"\n')
    check_behaviours(mapped, ["nav_stack", "moonwalk"])
    assert "spinning" not in mapped.behaviours  # a lab's table replaces the default one


def test_task_end_and_session_end_hold_the_robot():
    ex = running()
    effects = ex.task_ended(0, now=1.0)
    assert effects[0] == ZERO and SetLight(red=True) in effects
    assert ex.stack_velocity(Velocity(0.3, 0.0), now=1.1) == []
    ex.task_started(1, GOAL, START, now=2.0)
    assert ex.status().distance_to_start == pytest.approx(10.0)
    assert ex.status().distance_to_goal == pytest.approx(0.0)
    assert ex.stop(now=3.0)[0] == ZERO


def test_a_behaviour_for_another_task_is_ignored_with_a_fault():
    ex = running()
    effects = ex.behaviour_changed(3, "spinning", now=1.0)
    assert len(effects) == 1 and isinstance(effects[0], Fault)
    assert ex.behaviour == "nav_stack"


def test_reconnecting_mid_task_catches_up_with_a_pause():
    ex = running()
    effects = ex.catch_up(in_task=True, paused=True, now=1.0)
    assert effects[0] == ZERO and ex.status().paused
    ex.task_started(0, START, GOAL, now=1.1)  # the same task again: the behaviour stays
    assert ex.behaviour == "nav_stack"
    assert of(ex.behaviour_changed(0, "nav_stack", now=1.1), SendGoal) == []


def test_the_status_changes_only_with_light_behaviour_pause_or_task():
    ex = running()
    assert of(ex.pose_update(Pose2D(1.0, 0.0)), StatusChanged) == []
    assert of(ex.behaviour_changed(0, "spinning", now=1.0), StatusChanged)


@pytest.mark.parametrize(
    "text, key",
    [
        ('[motion]\nspin_angular = "fast"\n', "motion.spin_angular"),
        ("[motion]\nspin_angular = true\n", "motion.spin_angular"),
        ("[goal]\ntolerance_m = -1.0\n", "goal.tolerance_m"),
        ("[goal]\ntolerance_m = nan\n", "goal.tolerance_m"),
        ('[topics]\nbase = "/cmd_vel"\n', "topics.base"),
        ('[wrong_way]\nrule = "per_task"\n', "wrong_way"),
        ('[behaviours]\nnav_stack = "fly"\n', "behaviours.nav_stack"),
        ("use_sim_time = 1\n", "use_sim_time"),
        ('[topics]\npose = "not a topic"\n', "topics.pose"),
        ("[streams]\nmap_max_cells = 0\n", "streams.map_max_cells"),
    ],
)
def test_bad_parameters_are_refused_with_the_key(text, key):
    with pytest.raises(ParamsError, match=key.replace(".", r"\.")):
        parse_params(text, source="lab.toml")


def test_the_default_parameters_fit_nav2():
    params = parse_params("")
    assert params.topics.goal == "/goal_pose" and params.topics.base_cmd_vel == "/cmd_vel"
    assert params.goal.tolerance_m == 1.2
    assert params.behaviours == {
        "nav_stack": Execution.NAVIGATE,
        "spinning": Execution.SPIN,
        "wrong_way": Execution.WRONG_WAY,
    }


def test_after_a_dropped_connection_the_catch_up_sends_the_goal_again():
    ex = running()
    assert ex.stop(now=1.0)[0] == ZERO  # stop_on_disconnect
    assert ex.stack_velocity(Velocity(0.3, 0.0), now=1.1) == []
    ex.catch_up(in_task=True, paused=False, now=2.0)
    ex.task_started(0, START, GOAL, now=2.0)  # what the server sends a robot that reconnects
    assert of(ex.behaviour_changed(0, "nav_stack", now=2.0), SendGoal) == [SendGoal(GOAL)]
    assert ex.stack_velocity(Velocity(0.3, 0.0), now=2.1) == [Velocity(0.3, 0.0)]
