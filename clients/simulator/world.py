"""A deterministic 2D world for the simulator: the map, the robot's behaviours, the follower, other
pedestrians, gaze and the 73 facial features. Pure: no clock, no I/O, one seeded numpy Generator.
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from dataclasses import dataclass, field
from functools import cache

import numpy as np

from protocol.features import FACIAL_FEATURES

RESOLUTION = 0.1  # metres per cell, as the lab map of the paper
MAP_WIDTH = 300  # cells: 30 m
MAP_HEIGHT = 200  # cells: 20 m

ROBOT_MAX_SPEED = 1.0  # m/s
# Cruise speeds: guiding a person walking behind is slower than the robot can go.
CRUISE_SPEED = {"nav_stack": 0.7, "wrong_way": 0.8}
ROBOT_MAX_TURN = 1.5  # rad/s
ROBOT_ACCEL = 1.0  # m/s^2
ROBOT_BRAKE = 3.0  # m/s^2; brakes hard so that spinning starts almost on the spot
ROBOT_TURN_ACCEL = 6.0  # rad/s^2
GOAL_TOLERANCE = 0.5  # m: goal_reached below this distance (nav_stack only)
LOOKAHEAD = 0.7  # m, pure pursuit

ROBOT_INFLATION = 0.4  # m: lethal band of the planning grid
SOCIAL_BAND = 1.0  # m: cost decays to nominal at this distance from obstacles
SOCIAL_COST = 3.0  # extra cost at the edge of the lethal band
ROBOT_RADIUS = 0.25  # m: collision footprint
PERSON_RADIUS = 0.2  # m
PEDESTRIAN_MARGIN = 0.35  # m: inflation of the pedestrians' coarse grid
PEDESTRIAN_CELL = 5  # fine cells per coarse cell (0.5 m)
# Inflating the A* heuristic trades a few percent of path cost for far fewer expanded cells.
HEURISTIC_WEIGHT = 1.3

PARTICIPANT_MAX_SPEED = 1.5
PARTICIPANT_ACCEL = 2.5
PERSONAL_SPACE = 0.85  # m: the follower backs off / steps aside when the robot comes closer
EYE_HEIGHT = 1.6  # m
ROBOT_HEIGHT = 0.45  # m: where the follower looks at on the robot

KNOWN_BEHAVIOURS = ("nav_stack", "spinning", "wrong_way")

SQRT2 = math.sqrt(2.0)
TWO_PI = 2.0 * math.pi


def wrap_angle(a: float) -> float:
    return (a + math.pi) % TWO_PI - math.pi


def _clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


# ------------------------------------------------------------------------------------------ map

# Boxes (x0, y0, x1, y1) in metres: three rooms in a row, joined by one door 2.5 m wide in each
# wall, at opposite ends, so that every default task's route zig-zags through the lab (27-45 m).
WALLS: tuple[tuple[float, float, float, float], ...] = (
    (0.0, 0.0, 30.0, 0.2),
    (0.0, 19.8, 30.0, 20.0),
    (0.0, 0.0, 0.2, 20.0),
    (29.8, 0.0, 30.0, 20.0),
    (9.9, 0.0, 10.1, 14.5),
    (9.9, 17.0, 10.1, 20.0),  # door at y 14.5-17
    (19.9, 0.0, 20.1, 2.5),
    (19.9, 5.0, 20.1, 20.0),  # door at y 2.5-5
    (5.0, 5.0, 7.0, 6.2),
    (6.2, 14.2, 6.8, 14.8),  # room 1: table, pillar
    (12.7, 3.7, 13.3, 4.3),
    (16.7, 3.7, 17.3, 4.3),
    (12.7, 9.7, 13.3, 10.3),
    (16.7, 9.7, 17.3, 10.3),
    (12.5, 12.8, 17.5, 13.4),  # room 2: four pillars and a shelf
    (23.0, 9.0, 25.5, 10.2),
    (27.5, 6.0, 28.1, 6.6),
    (22.5, 14.0, 23.1, 14.6),  # room 3
)


_NEIGHBOURS = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))


class PlanGrid:
    """A grid for A*: passable cells with a traversal cost, flattened into lists for speed."""

    def __init__(self, passable: np.ndarray, cost: np.ndarray, resolution: float):
        passable = passable.copy()
        # An impassable border lets the search skip bounds checks.
        passable[0, :] = passable[-1, :] = passable[:, 0] = passable[:, -1] = False
        self.height, self.width = passable.shape
        self.resolution = resolution
        self.passable_array = passable
        self.passable = passable.ravel().tolist()
        self.cost = cost.ravel().tolist()
        w = self.width
        # (flat offset, step length, the two orthogonal cells a diagonal move must not cut through)
        self._moves = [
            (dx + dy * w, SQRT2 if dx and dy else 1.0, dx if dy else 0, dy * w if dx else 0)
            for dx, dy in _NEIGHBOURS
        ]
        self.component = self._components()

    def cell(self, x: float, y: float) -> int:
        cx = min(max(int(x / self.resolution), 0), self.width - 1)
        cy = min(max(int(y / self.resolution), 0), self.height - 1)
        return cy * self.width + cx

    def centre(self, index: int) -> tuple[float, float]:
        return (
            (index % self.width + 0.5) * self.resolution,
            (index // self.width + 0.5) * self.resolution,
        )

    def is_passable(self, x: float, y: float) -> bool:
        return self.passable[self.cell(x, y)]

    def _components(self) -> list[int]:
        label = [-1] * len(self.passable)
        current = 0
        w = self.width
        for start, ok in enumerate(self.passable):
            if not ok or label[start] >= 0:
                continue
            label[start] = current
            queue = [start]
            while queue:
                cur = queue.pop()
                for off in (1, -1, w, -w):
                    n = cur + off
                    if self.passable[n] and label[n] < 0:
                        label[n] = current
                        queue.append(n)
            current += 1
        return label

    def nearest_passable(self, index: int, max_radius: int = 15) -> int | None:
        if self.passable[index]:
            return index
        cx, cy = index % self.width, index // self.width
        best, best_d = None, math.inf
        for r in range(1, max_radius + 1):
            for dy in range(-r, r + 1):
                for dx in (-r, r) if abs(dy) != r else range(-r, r + 1):
                    x, y = cx + dx, cy + dy
                    if (
                        0 <= x < self.width
                        and 0 <= y < self.height
                        and self.passable[y * self.width + x]
                    ):
                        d = dx * dx + dy * dy
                        if d < best_d:
                            best, best_d = y * self.width + x, d
            if best is not None:
                return best
        return None

    def plan(
        self, start: tuple[float, float], goal: tuple[float, float]
    ) -> list[tuple[float, float]] | None:
        """The cheapest 8-connected path from start to goal (cell centres), or None if
        unreachable."""
        s = self.nearest_passable(self.cell(*start))
        g = self.nearest_passable(self.cell(*goal))
        if s is None or g is None or self.component[s] != self.component[g]:
            return None
        cells = self._astar(s, g)
        return [self.centre(c) for c in cells]

    def _astar(self, s: int, g: int) -> list[int]:
        w = self.width
        passable, cost, moves = self.passable, self.cost, self._moves
        gx, gy = g % w, g // w
        n_cells = len(passable)
        best = [math.inf] * n_cells
        parent = [-1] * n_cells
        closed = bytearray(n_cells)
        best[s] = 0.0
        heap = [(0.0, s)]
        diag = SQRT2 - 2.0
        k = HEURISTIC_WEIGHT
        pop, push = heapq.heappop, heapq.heappush
        while heap:
            _, cur = pop(heap)
            if closed[cur]:
                continue
            if cur == g:
                break
            closed[cur] = 1
            base, c_cur = best[cur], cost[cur]
            for off, step, side_a, side_b in moves:
                n = cur + off
                if closed[n] or not passable[n]:
                    continue
                if side_a and not (passable[cur + side_a] and passable[cur + side_b]):
                    continue
                ng = base + step * 0.5 * (c_cur + cost[n])
                if ng < best[n]:
                    best[n] = ng
                    parent[n] = cur
                    dx = abs(n % w - gx)
                    dy = abs(n // w - gy)
                    push(heap, (ng + k * (dx + dy + diag * (dx if dx < dy else dy)), n))
        path = [g]
        while path[-1] != s:
            path.append(parent[path[-1]])
        path.reverse()
        return path


@dataclass(frozen=True)
class StaticMap:
    occupancy: np.ndarray  # (height, width) int8, 0 free / 100 occupied
    clearance: np.ndarray  # (height, width) metres to the nearest occupied cell (capped)
    robot_grid: PlanGrid
    pedestrian_grid: PlanGrid
    robot_blocked: np.ndarray  # bool: the robot's footprint would touch an obstacle
    person_blocked: np.ndarray  # bool, for the follower
    free_points: np.ndarray  # (n, 2) centres of robot-passable cells, for wrong goals
    free_component: np.ndarray  # (n,) the robot grid's component of each free point
    occupancy_list: list[int] = field(repr=False)


def _clearance(occupied: np.ndarray, max_cells: int) -> np.ndarray:
    """Euclidean distance (metres) to the nearest occupied cell, capped at max_cells; outside the
    map counts as occupied."""
    h, w = occupied.shape
    padded = np.pad(occupied, max_cells, constant_values=True)
    dist = np.full((h, w), max_cells + 1.0)
    for dy in range(-max_cells, max_cells + 1):
        for dx in range(-max_cells, max_cells + 1):
            d = math.hypot(dx, dy)
            if d > max_cells:
                continue
            window = padded[
                max_cells + dy : max_cells + dy + h, max_cells + dx : max_cells + dx + w
            ]
            np.minimum(dist, np.where(window, d, np.inf), out=dist)
    return dist * RESOLUTION


@cache
def static_map() -> StaticMap:
    """The lab map (built once per process: it is the same for every world)."""
    occupancy = np.zeros((MAP_HEIGHT, MAP_WIDTH), dtype=np.int8)
    for x0, y0, x1, y1 in WALLS:
        occupancy[
            round(y0 / RESOLUTION) : round(y1 / RESOLUTION),
            round(x0 / RESOLUTION) : round(x1 / RESOLUTION),
        ] = 100
    occupied = occupancy > 0
    clearance = _clearance(occupied, int(round(SOCIAL_BAND / RESOLUTION)) + 1)

    passable = clearance >= ROBOT_INFLATION
    band = np.clip((SOCIAL_BAND - clearance) / (SOCIAL_BAND - ROBOT_INFLATION), 0.0, 1.0)
    robot_grid = PlanGrid(passable, 1.0 + SOCIAL_COST * band, RESOLUTION)

    k = PEDESTRIAN_CELL
    ok = (
        (clearance >= PEDESTRIAN_MARGIN)
        .reshape(MAP_HEIGHT // k, k, MAP_WIDTH // k, k)
        .all(axis=(1, 3))
    )
    pedestrian_grid = PlanGrid(ok, np.ones(ok.shape), RESOLUTION * k)

    idx = np.flatnonzero(robot_grid.passable_array.ravel())
    points = np.stack(
        [(idx % MAP_WIDTH + 0.5) * RESOLUTION, (idx // MAP_WIDTH + 0.5) * RESOLUTION], axis=1
    )
    component = np.asarray(robot_grid.component)[idx]
    return StaticMap(
        occupancy=occupancy,
        clearance=clearance,
        robot_grid=robot_grid,
        pedestrian_grid=pedestrian_grid,
        robot_blocked=clearance < ROBOT_RADIUS,
        person_blocked=clearance < PERSON_RADIUS,
        free_points=points,
        free_component=component,
        occupancy_list=occupancy.ravel().astype(int).tolist(),
    )


# ------------------------------------------------------------------------------- the face model

_F = {name: i for i, name in enumerate(FACIAL_FEATURES)}
_N_FACE = len(FACIAL_FEATURES)


def _idx(*names: str) -> list[int]:
    return [_F[n] for n in names]


_PUPIL_D = _idx("pupil_diameter_mm_left", "pupil_diameter_mm_right", "pupil_diameter_mm_combined")
_LIP_START = _F["jaw_right"]


def _face_loadings() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """How arousal, confusion and a startle move each feature (before per-person expressiveness)."""
    arousal, confusion, startle = np.zeros(_N_FACE), np.zeros(_N_FACE), np.zeros(_N_FACE)
    arousal[_PUPIL_D] = 0.5  # pupils dilate with arousal
    arousal[_idx("eye_wide_left", "eye_wide_right")] = 0.12
    arousal[_idx("jaw_open")] = 0.03
    confusion[_idx("eye_frown_left", "eye_frown_right")] = 0.25
    confusion[_idx("eye_squeeze_left", "eye_squeeze_right")] = 0.08
    confusion[_idx("mouth_sad_right", "mouth_sad_left")] = 0.12
    confusion[_idx("mouth_pout")] = 0.06
    confusion[_idx("mouth_lower_overturn")] = 0.05
    confusion[_idx("cheek_suck")] = 0.03
    confusion[_idx("mouth_smile_right", "mouth_smile_left")] = -0.08
    startle[_idx("eye_wide_left", "eye_wide_right")] = 0.45
    startle[_idx("jaw_open")] = 0.18
    startle[_idx("mouth_ape_shape")] = 0.3
    startle[_idx("mouth_upper_upright", "mouth_upper_upleft")] = 0.06
    startle[_PUPIL_D] = 0.2
    return arousal, confusion, startle


_LOAD_AROUSAL, _LOAD_CONFUSION, _LOAD_STARTLE = _face_loadings()

_FACE_LO = np.zeros(_N_FACE)
_FACE_HI = np.ones(_N_FACE)
for _name in FACIAL_FEATURES:
    if _name.startswith(("gaze_origin_mm", "gaze_direction")):
        _FACE_LO[_F[_name]], _FACE_HI[_F[_name]] = -np.inf, np.inf
    elif _name.startswith("pupil_diameter"):
        _FACE_LO[_F[_name]], _FACE_HI[_F[_name]] = 2.0, 5.0

# How the follower's affect reacts to what the robot does: (arousal, confusion, startle on notice).
AFFECT = {
    "nav_stack": (0.1, 0.05, 0.2),
    "spinning": (0.7, 0.6, 0.8),
    "wrong_way": (0.5, 0.7, 0.55),
}
NEUTRAL_AFFECT = (0.3, 0.3, 0.3)
# Seconds until the follower notices a switch: a spin is obvious, a wrong turn takes a while.
NOTICE_DELAY = {"nav_stack": (0.5, 2.0), "spinning": (0.4, 1.2), "wrong_way": (1.5, 4.0)}


class _Noise:
    """Scalar draws from the world's Generator, buffered: one numpy call per few thousand draws."""

    def __init__(self, rng: np.random.Generator, size: int = 4096):
        self._rng, self._size = rng, size
        self._normal: list[float] = []
        self._uniform: list[float] = []

    def normal(self) -> float:
        if not self._normal:
            self._normal = self._rng.standard_normal(self._size).tolist()
        return self._normal.pop()

    def uniform(self) -> float:
        if not self._uniform:
            self._uniform = self._rng.random(self._size).tolist()
        return self._uniform.pop()


@dataclass
class _Pedestrian:
    id: str
    x: float
    y: float
    yaw: float
    speed: float
    path: list[tuple[float, float]] = field(default_factory=list)
    i: int = 0
    wait: float = 0.0


# Attention targets of the follower's head and eyes.
_LOOK_ROBOT, _LOOK_AHEAD, _LOOK_PEDESTRIAN, _LOOK_SCAN, _LOOK_GOAL = range(5)


class World:
    """The simulated scene. Drive it with start_task / set_behaviour / step; read the stream
    payloads with the accessors (dicts matching protocol.messages' *Data models)."""

    def __init__(self, seed: int = 0, *, pedestrians: int | None = None):
        self.seed = seed
        self._seed_key = seed % (2**63)
        self._rng = np.random.default_rng(self._seed_key)
        self._noise = _Noise(self._rng)
        self.map = static_map()
        rng = self._rng

        self.task_index: int | None = None
        self.behaviour: str | None = None
        self.time = 0.0  # active seconds in the current task
        self.total_time = 0.0  # every stepped second, held or not
        self.held = False  # real-world pause: the robot stands, the world goes on
        self.goal_xy: tuple[float, float] | None = None
        self._log: list[tuple[float, str]] = []  # (task active time, behaviour) per segment
        self._segment_rng: np.random.Generator | None = None

        self.rx, self.ry, self.ryaw = 2.0, 2.0, 0.0
        self.rv = self.rw = 0.0
        self._path: list[tuple[float, float]] | None = None
        self._path_i = 0
        self._spin = 1.0
        self.plan_failed = False
        self.wrong_goal: tuple[float, float] | None = None

        # The follower, with per-person traits.
        self._follow_distance = float(rng.uniform(1.0, 1.5))
        self._expressive = float(rng.uniform(0.5, 1.2))
        self.px, self.py, self.pyaw = 0.8, 2.0, 0.0
        self.pvx = self.pvy = 0.0
        self.head_yaw = 0.0
        self._trail: deque[tuple[float, float]] = deque(maxlen=200)
        self._look = _LOOK_ROBOT
        self._look_until = 0.0
        self._scan_offset = 0.0
        self._look_ped = 0
        self.gaze_yaw = 0.0
        self.gaze_pitch = -0.5
        self._sacc_yaw = self._sacc_pitch = 0.0
        self._gaze_dropout = False

        self.arousal, self.confusion, self.startle = NEUTRAL_AFFECT[0], NEUTRAL_AFFECT[1], 0.0
        self._perceived: str | None = None
        self._notice: tuple[float, str] | None = None
        self._pupil_drift = 0.0
        self._next_blink = float(rng.uniform(0.5, 3.0))
        self._blink_start = -1.0

        ipd = float(rng.uniform(58.0, 68.0))
        base = np.zeros(_N_FACE)
        oy, oz = float(rng.uniform(-3, 3)), float(rng.uniform(-46, -36))
        for side, sign in (("left", 1.0), ("right", -1.0), ("combined", 0.0)):
            base[_F[f"gaze_origin_mm_{side}_x"]] = sign * ipd / 2
            base[_F[f"gaze_origin_mm_{side}_y"]] = oy
            base[_F[f"gaze_origin_mm_{side}_z"]] = oz
        pupil = float(rng.uniform(2.8, 4.0))
        asym = float(rng.normal(0.0, 0.1))
        base[_PUPIL_D] = (pupil + asym, pupil - asym, pupil)
        for name in ("eye_wide_left", "eye_wide_right", "eye_frown_left", "eye_frown_right"):
            base[_F[name]] = float(rng.uniform(0.0, 0.07))
        base[_idx("eye_squeeze_left", "eye_squeeze_right")] = float(rng.uniform(0.0, 0.05))
        lips = rng.uniform(0.0, 0.05, len(FACIAL_FEATURES) - _LIP_START)
        base[_LIP_START:] = lips
        base[[_F[n] for n in FACIAL_FEATURES if n.startswith("tongue")]] *= (
            0.15  # tongue rarely moves
        )
        base[_idx("mouth_smile_right", "mouth_smile_left")] = float(rng.uniform(0.02, 0.15))
        base[_F["jaw_open"]] = float(rng.uniform(0.01, 0.08))
        self._face_base = base
        self._open_base = float(rng.uniform(0.82, 0.96))
        sd = np.full(_N_FACE, 0.015)
        sd[[_F[n] for n in FACIAL_FEATURES if n.startswith("gaze_origin_mm")]] = 0.15
        sd[[_F[n] for n in FACIAL_FEATURES if n.startswith("gaze_direction")]] = 0.0  # computed
        sd[_PUPIL_D] = 0.04
        self._face_sd = sd

        count = int(rng.integers(3, 7)) if pedestrians is None else pedestrians
        self._pedestrians = [self._spawn_pedestrian(f"ped-{i}") for i in range(count)]

    # ---------------------------------------------------------------------------- task control

    def start_task(
        self,
        task_index: int,
        start_pose: tuple[float, float, float],
        goal: tuple[float, float],
        active_s: float = 0.0,
    ) -> None:
        """Place robot and follower at the task's start; the robot waits for its first behaviour.
        `active_s`: the task's active time now, for a world that joins a task midway (its
        behaviours' switch times are the task's)."""
        self.task_index = task_index
        self.goal_xy = (float(goal[0]), float(goal[1]))
        self.rx, self.ry, self.ryaw = (
            float(start_pose[0]),
            float(start_pose[1]),
            float(start_pose[2]),
        )
        self.rv = self.rw = 0.0
        self.behaviour = None
        self._path = None
        self.wrong_goal = None
        self.plan_failed = False
        self.time = float(active_s)
        self.held = False
        self._log = []
        self._segment_rng = None

        # The follower starts behind the robot (or beside it where a wall is in the way).
        for angle in (math.pi, 0.75 * math.pi, -0.75 * math.pi, 0.5 * math.pi, -0.5 * math.pi, 0.0):
            d = self._follow_distance
            x = self.rx + d * math.cos(self.ryaw + angle)
            y = self.ry + d * math.sin(self.ryaw + angle)
            if not self._person_blocked(x, y):
                break
        self.px, self.py = x, y
        self.pvx = self.pvy = 0.0
        self.pyaw = self.head_yaw = self.gaze_yaw = math.atan2(self.ry - y, self.rx - x)
        self._trail.clear()
        self._trail.extend(((x, y), (self.rx, self.ry)))
        self._look, self._look_until = _LOOK_ROBOT, self.total_time + 1.0
        self._perceived, self._notice = None, None

        for i, ped in enumerate(self._pedestrians):
            if (
                min(math.hypot(ped.x - self.rx, ped.y - self.ry), math.hypot(ped.x - x, ped.y - y))
                < 2.5
            ):
                self._pedestrians[i] = self._spawn_pedestrian(ped.id)

    def end_task(self) -> None:
        """The task is over: the robot stops until the next task starts."""
        self.behaviour = None
        self._path = None

    def set_behaviour(self, name: str) -> None:
        """Switch the robot's behaviour; unknown names make it stand still."""
        if self.task_index is None:
            raise RuntimeError("set_behaviour before start_task")
        segment = len(self._log)
        self._log.append((self.time, name))
        self.behaviour = name
        # Per-segment randomness depends on (seed, task, segment) alone, not on how far we stepped.
        rng = np.random.default_rng([self._seed_key, self.task_index, segment])
        self._segment_rng = rng
        self._path, self.wrong_goal, self.plan_failed = None, None, False
        if name == "nav_stack":
            self._plan_to(self.goal_xy)
        elif name == "spinning":
            self._spin = float(rng.choice((-1.0, 1.0)) * rng.uniform(0.9, 1.3))
        elif name == "wrong_way":
            self._choose_wrong_goal()
        lo, hi = NOTICE_DELAY.get(name, (1.0, 3.0))
        self._notice = (self.time + float(rng.uniform(lo, hi)), name)

    def hold(self, held: bool) -> None:
        """Real-world pause (red light): the robot stands and active time stops, people go on."""
        self.held = held

    @property
    def goal_reached(self) -> bool:
        if self.behaviour != "nav_stack" or self.goal_xy is None:
            return False
        return math.hypot(self.rx - self.goal_xy[0], self.ry - self.goal_xy[1]) <= GOAL_TOLERANCE

    def distance_to_goal(self) -> float:
        if self.goal_xy is None:
            return math.nan
        return math.hypot(self.rx - self.goal_xy[0], self.ry - self.goal_xy[1])

    def recent_behaviours(self, window_s: float) -> list[tuple[str, float]]:
        """(behaviour, active seconds) shown in the last window_s of this task, oldest first."""
        start = self.time - window_s
        out = []
        for i, (t0, name) in enumerate(self._log):
            t1 = self._log[i + 1][0] if i + 1 < len(self._log) else self.time
            seconds = min(t1, self.time) - max(t0, start)
            if seconds > 0:
                out.append((name, seconds))
        return out

    # -------------------------------------------------------------------------------- planning

    def plan(
        self, start: tuple[float, float], goal: tuple[float, float]
    ) -> list[tuple[float, float]] | None:
        return self.map.robot_grid.plan(start, goal)

    def _plan_to(self, target: tuple[float, float] | None) -> bool:
        path = None if target is None else self.plan((self.rx, self.ry), target)
        if path is not None:
            path[-1] = target  # end exactly on the target, not on its cell centre
        self._path, self._path_i = path, 0
        self.plan_failed = path is None
        return path is not None

    def _choose_wrong_goal(self) -> None:
        """A free point the robot can reach within the segment that lies well away from the goal."""
        rng = self._segment_rng
        points = self.map.free_points
        here = self.map.robot_grid.nearest_passable(self.map.robot_grid.cell(self.rx, self.ry))
        if here is None:
            self.plan_failed = True
            return
        same = self.map.free_component == self.map.robot_grid.component[here]
        pick = points[
            rng.choice(np.flatnonzero(same), size=min(300, int(same.sum())), replace=False)
        ]
        gx, gy = self.goal_xy
        d_goal_now = math.hypot(self.rx - gx, self.ry - gy)
        d_goal = np.hypot(pick[:, 0] - gx, pick[:, 1] - gy)
        d_robot = np.hypot(pick[:, 0] - self.rx, pick[:, 1] - self.ry)
        good = np.flatnonzero((d_goal > d_goal_now + 4.0) & (d_robot > 5.0) & (d_robot < 16.0))
        if good.size == 0:  # cornered: go as far from the goal as we can
            good = np.argsort(-(d_goal - 0.3 * d_robot))[:3]
        fallback = None
        for i in good[:4]:
            target = (float(pick[i, 0]), float(pick[i, 1]))
            if not self._plan_to(target):
                continue
            length = len(self._path) * RESOLUTION
            if length < 2.0 * float(d_robot[i]) + 2.0:  # not a long detour back past the goal
                self.wrong_goal = target
                return
            fallback = fallback or target
        if fallback is not None:
            self._plan_to(fallback)
            self.wrong_goal = fallback

    # ------------------------------------------------------------------------------------ step

    def step(self, dt: float) -> None:
        """Advance the world by dt seconds (simulated)."""
        self.total_time += dt
        if self.task_index is not None and not self.held:
            self.time += dt
        self._step_robot(dt)
        self._step_participant(dt)
        self._step_pedestrians(dt)
        self._step_attention(dt)
        self._step_affect(dt)

    def _robot_command(self) -> tuple[float, float]:
        if self.held or self.task_index is None:
            return 0.0, 0.0
        if self.behaviour == "spinning":
            return 0.0, self._spin
        if self.behaviour not in ("nav_stack", "wrong_way") or self._path is None:
            return 0.0, 0.0
        path, i = self._path, self._path_i
        x, y = self.rx, self.ry
        last = len(path) - 1
        while i < last and math.hypot(path[i][0] - x, path[i][1] - y) < LOOKAHEAD:
            i += 1
        self._path_i = i
        tx, ty = path[i]
        if math.hypot(tx - x, ty - y) > 2.0:  # pushed off the path: plan again from here
            self._plan_to(path[-1])
            return 0.0, 0.0
        fx, fy = path[-1]
        d_final = math.hypot(fx - x, fy - y)
        if d_final < 0.2:
            if self.behaviour == "wrong_way":  # arrived at the wrong goal: pick another one
                self._choose_wrong_goal()
            return 0.0, 0.0
        err = wrap_angle(math.atan2(ty - y, tx - x) - self.ryaw)
        w = _clamp(2.2 * err, -ROBOT_MAX_TURN, ROBOT_MAX_TURN)
        c = math.cos(err)
        v = (
            CRUISE_SPEED[self.behaviour] * c * c if c > 0 else 0.0
        )  # turn on the spot when facing away
        return min(v, 0.8 * d_final), w

    def _step_robot(self, dt: float) -> None:
        v_cmd, w_cmd = self._robot_command()
        dv = v_cmd - self.rv
        self.rv += _clamp(dv, -ROBOT_BRAKE * dt, ROBOT_ACCEL * dt)
        self.rw += _clamp(w_cmd - self.rw, -ROBOT_TURN_ACCEL * dt, ROBOT_TURN_ACCEL * dt)
        if self.rv != 0.0:
            nx = self.rx + self.rv * math.cos(self.ryaw) * dt
            ny = self.ry + self.rv * math.sin(self.ryaw) * dt
            if self._robot_blocked(nx, ny):
                self.rv = 0.0
            else:
                self.rx, self.ry = nx, ny
        self.ryaw = wrap_angle(self.ryaw + self.rw * dt)
        lx, ly = self._trail[-1] if self._trail else (math.inf, math.inf)
        if math.hypot(self.rx - lx, self.ry - ly) >= 0.05:
            self._trail.append((self.rx, self.ry))

    def _robot_blocked(self, x: float, y: float) -> bool:
        cx, cy = int(x / RESOLUTION), int(y / RESOLUTION)
        if not (0 <= cx < MAP_WIDTH and 0 <= cy < MAP_HEIGHT):
            return True
        return bool(self.map.robot_blocked[cy, cx])

    def _person_blocked(self, x: float, y: float) -> bool:
        cx, cy = int(x / RESOLUTION), int(y / RESOLUTION)
        if not (0 <= cx < MAP_WIDTH and 0 <= cy < MAP_HEIGHT):
            return True
        return bool(self.map.person_blocked[cy, cx])

    def _follow_target(self) -> tuple[float, float]:
        """The point follow_distance back along the robot's trail."""
        remaining = self._follow_distance
        prev_x, prev_y = self.rx, self.ry
        for x, y in reversed(self._trail):
            seg = math.hypot(x - prev_x, y - prev_y)
            if seg >= remaining:
                f = remaining / seg
                return prev_x + (x - prev_x) * f, prev_y + (y - prev_y) * f
            remaining -= seg
            prev_x, prev_y = x, y
        return prev_x, prev_y

    def _step_participant(self, dt: float) -> None:
        vx_des = vy_des = 0.0
        if not self.held and self.task_index is not None:
            tx, ty = self._follow_target()
            dx, dy = tx - self.px, ty - self.py
            d = math.hypot(dx, dy)
            if d > 0.05:
                speed = min(PARTICIPANT_MAX_SPEED, 1.8 * d)
                vx_des, vy_des = dx / d * speed, dy / d * speed
            ax, ay = self.px - self.rx, self.py - self.ry
            rd = math.hypot(ax, ay)
            if 1e-6 < rd < PERSONAL_SPACE:
                # Too close to the robot: back off and step to the side the person is already on.
                push = 2.0 * (PERSONAL_SPACE - rd) / PERSONAL_SPACE
                hx, hy = math.cos(self.ryaw), math.sin(self.ryaw)
                side = 1.0 if hx * ay - hy * ax >= 0 else -1.0
                vx_des += push * (ax / rd - 0.7 * side * hy)
                vy_des += push * (ay / rd + 0.7 * side * hx)
            s = math.hypot(vx_des, vy_des)
            if s > PARTICIPANT_MAX_SPEED:
                vx_des, vy_des = (
                    vx_des / s * PARTICIPANT_MAX_SPEED,
                    vy_des / s * PARTICIPANT_MAX_SPEED,
                )
        dvx, dvy = vx_des - self.pvx, vy_des - self.pvy
        dv = math.hypot(dvx, dvy)
        if dv > PARTICIPANT_ACCEL * dt:
            dvx, dvy = dvx / dv * PARTICIPANT_ACCEL * dt, dvy / dv * PARTICIPANT_ACCEL * dt
        self.pvx += dvx
        self.pvy += dvy
        nx, ny = self.px + self.pvx * dt, self.py + self.pvy * dt
        if self._person_blocked(nx, ny):  # slide along the wall
            if not self._person_blocked(nx, self.py):
                ny, self.pvy = self.py, 0.0
            elif not self._person_blocked(self.px, ny):
                nx, self.pvx = self.px, 0.0
            else:
                nx, ny, self.pvx, self.pvy = self.px, self.py, 0.0, 0.0
        self.px, self.py = nx, ny

        speed = math.hypot(self.pvx, self.pvy)
        if speed > 0.25:
            err, rate = wrap_angle(math.atan2(self.pvy, self.pvx) - self.pyaw), 3.0
        else:
            err = wrap_angle(math.atan2(self.ry - self.py, self.rx - self.px) - self.pyaw)
            err, rate = (err if abs(err) > 0.4 else 0.0), 1.0  # standing: turn only when needed
        self.pyaw = wrap_angle(self.pyaw + _clamp(err, -rate * dt, rate * dt))

    def _spawn_pedestrian(self, pid: str) -> _Pedestrian:
        grid = self.map.pedestrian_grid
        rng = self._rng
        while True:
            x, y = float(rng.uniform(0.5, 29.5)), float(rng.uniform(0.5, 19.5))
            if grid.is_passable(x, y) and math.hypot(x - self.rx, y - self.ry) > 3.0:
                return _Pedestrian(
                    pid,
                    x,
                    y,
                    float(rng.uniform(-math.pi, math.pi)),
                    float(rng.uniform(0.9, 1.4)),
                    wait=float(rng.uniform(0.0, 2.0)),
                )

    def _new_pedestrian_route(self, ped: _Pedestrian) -> None:
        grid = self.map.pedestrian_grid
        for _ in range(8):
            x, y = self._noise.uniform() * 29.0 + 0.5, self._noise.uniform() * 19.0 + 0.5
            if not grid.is_passable(x, y) or math.hypot(x - ped.x, y - ped.y) < 5.0:
                continue
            path = grid.plan((ped.x, ped.y), (x, y))
            if path:
                ped.path, ped.i = path, 0
                return
        ped.wait = 1.0  # no route this time: stand a moment and try again

    def _step_pedestrians(self, dt: float) -> None:
        for ped in self._pedestrians:
            if ped.wait > 0.0:
                ped.wait -= dt
                continue
            if ped.i >= len(ped.path):
                ped.path = []
                self._new_pedestrian_route(ped)
                if not ped.path:
                    continue
            tx, ty = ped.path[ped.i]
            if math.hypot(tx - ped.x, ty - ped.y) < 0.4:
                ped.i += 1
                if ped.i >= len(ped.path):
                    ped.wait = self._noise.uniform() * 3.0  # linger at the waypoint
                continue
            err = wrap_angle(math.atan2(ty - ped.y, tx - ped.x) - ped.yaw)
            ped.yaw = wrap_angle(ped.yaw + _clamp(err, -4.0 * dt, 4.0 * dt))
            speed = ped.speed * max(0.0, math.cos(err))
            hx, hy = math.cos(ped.yaw), math.sin(ped.yaw)
            for ox, oy in ((self.rx, self.ry), (self.px, self.py)):
                ax, ay = ox - ped.x, oy - ped.y
                if math.hypot(ax, ay) < 1.0 and ax * hx + ay * hy > 0:  # someone right ahead
                    speed *= 0.2
            ped.x += speed * hx * dt
            ped.y += speed * hy * dt

    def _look_point(self) -> tuple[float, float, float]:
        """(x, y, height) the follower is attending to."""
        if self._look == _LOOK_AHEAD:
            return self.rx + 2.0 * math.cos(self.ryaw), self.ry + 2.0 * math.sin(self.ryaw), 0.0
        if self._look == _LOOK_GOAL and self.goal_xy is not None:
            return self.goal_xy[0], self.goal_xy[1], 0.0
        if self._look == _LOOK_PEDESTRIAN and self._pedestrians:
            ped = self._pedestrians[self._look_ped % len(self._pedestrians)]
            return ped.x, ped.y, EYE_HEIGHT
        if self._look == _LOOK_SCAN:
            a = self.pyaw + self._scan_offset
            return self.px + 4.0 * math.cos(a), self.py + 4.0 * math.sin(a), 1.2
        return self.rx, self.ry, ROBOT_HEIGHT

    def _step_attention(self, dt: float) -> None:
        noise = self._noise
        if self.total_time >= self._look_until:
            misbehaving = self._perceived in ("spinning", "wrong_way")
            p_robot = 0.8 if misbehaving else 0.55
            u = noise.uniform()
            if u < p_robot:
                self._look = _LOOK_ROBOT
            elif u < p_robot + 0.15:
                self._look = _LOOK_AHEAD
            elif u < p_robot + 0.25:
                self._look = _LOOK_PEDESTRIAN
                self._look_ped = int(noise.uniform() * 1000)
            elif u < p_robot + 0.33:
                self._look = _LOOK_GOAL
            else:
                self._look = _LOOK_SCAN
                self._scan_offset = (noise.uniform() * 2.0 - 1.0) * 1.2
            dwell = 1.8 if self._look == _LOOK_ROBOT else 0.9
            self._look_until = self.total_time + dwell * (0.4 + 1.2 * noise.uniform())

        if self.held:  # answering on the phone: looking down at the hand
            target_yaw, pitch = self.pyaw, -0.9
        else:
            lx, ly, lh = self._look_point()
            dx, dy = lx - self.px, ly - self.py
            target_yaw = math.atan2(dy, dx)
            pitch = -math.atan2(EYE_HEIGHT - lh, max(math.hypot(dx, dy), 0.3))
        rel = _clamp(wrap_angle(target_yaw - self.pyaw), -1.3, 1.3)  # the neck has limits
        head_target = self.pyaw + rel
        self.head_yaw = wrap_angle(
            self.head_yaw
            + wrap_angle(head_target - self.head_yaw) * min(1.0, dt / 0.2)
            + 0.002 * noise.normal()
        )
        if noise.uniform() < 2.5 * dt:  # a saccade: a new fixation near the target
            self._sacc_yaw, self._sacc_pitch = 0.035 * noise.normal(), 0.03 * noise.normal()
            self._gaze_dropout = noise.uniform() < 0.01
        eye = _clamp(wrap_angle(target_yaw + self._sacc_yaw - self.head_yaw), -0.55, 0.55)
        self.gaze_yaw = wrap_angle(self.head_yaw + eye + 0.003 * noise.normal())
        self.gaze_pitch = _clamp(pitch + self._sacc_pitch + 0.003 * noise.normal(), -1.3, 1.0)

    def _step_affect(self, dt: float) -> None:
        if self._notice is not None and self.time >= self._notice[0]:
            self._perceived = self._notice[1]
            self._notice = None
            self.startle += AFFECT.get(self._perceived, NEUTRAL_AFFECT)[2]
        target_a, target_c, _ = (
            AFFECT.get(self._perceived, NEUTRAL_AFFECT) if self._perceived else NEUTRAL_AFFECT
        )
        self.arousal += (target_a - self.arousal) * min(1.0, dt / 2.5)
        self.confusion += (target_c - self.confusion) * min(1.0, dt / 3.0)
        self.startle -= self.startle * min(1.0, dt / 1.2)
        self._pupil_drift += (
            -self._pupil_drift * dt / 5.0 + 0.05 * math.sqrt(dt) * self._noise.normal()
        )
        if self.total_time >= self._next_blink:
            self._blink_start = self.total_time
            self._next_blink = (
                self.total_time + 0.15 + 0.5 + 3.0 * -math.log(1.0 - self._noise.uniform() * 0.999)
            )

    def _eye_closure(self) -> float:
        phase = (self.total_time - self._blink_start) / 0.15
        return math.sin(math.pi * phase) if 0.0 <= phase <= 1.0 else 0.0

    # ------------------------------------------------------------------------- stream payloads

    def robot_pose(self) -> dict:
        return {"x": round(self.rx, 4), "y": round(self.ry, 4), "yaw": round(self.ryaw, 4)}

    def participant_pose(self) -> dict:
        """Body and head yaw, both in the map frame."""
        return {
            "x": round(self.px, 4),
            "y": round(self.py, 4),
            "yaw": round(self.pyaw, 4),
            "head_yaw": round(self.head_yaw, 4),
        }

    def pedestrians(self) -> dict:
        return {
            "agents": [
                {"id": p.id, "x": round(p.x, 4), "y": round(p.y, 4), "yaw": round(p.yaw, 4)}
                for p in self._pedestrians
            ]
        }

    def gaze(self) -> dict:
        valid = self._eye_closure() < 0.7 and not self._gaze_dropout
        return {"yaw": round(self.gaze_yaw, 4), "pitch": round(self.gaze_pitch, 4), "valid": valid}

    def face(self) -> dict:
        """The 73 features in protocol.features order; eyes follow the gaze, the rest the affect."""
        e = self._expressive
        v = self._face_base + e * (
            _LOAD_AROUSAL * self.arousal
            + _LOAD_CONFUSION * self.confusion
            + _LOAD_STARTLE * self.startle
        )
        v += self._rng.standard_normal(_N_FACE) * self._face_sd
        v[_PUPIL_D] += self._pupil_drift
        closure = self._eye_closure()
        # Eye-in-head direction; the head takes up half of the pitch. SRanipal's frame is
        # right-handed with y up and z forward, so +x is the wearer's LEFT (Unity flips x).
        yaw_eye = wrap_angle(self.gaze_yaw - self.head_yaw)
        pitch_eye = 0.5 * self.gaze_pitch
        for side, verge in (("left", -0.02), ("right", 0.02), ("combined", 0.0)):
            a = yaw_eye + verge
            dx, dy, dz = (
                math.sin(a) * math.cos(pitch_eye),
                math.sin(pitch_eye),
                math.cos(a) * math.cos(pitch_eye),
            )
            v[_F[f"gaze_direction_normalized_{side}_x"]] = dx
            v[_F[f"gaze_direction_normalized_{side}_y"]] = dy
            v[_F[f"gaze_direction_normalized_{side}_z"]] = dz
            v[_F[f"pupil_position_in_sensor_area_{side}_x"]] = (
                0.5 + 0.3 * dx + 0.01 * self._noise.normal()
            )
            v[_F[f"pupil_position_in_sensor_area_{side}_y"]] = (
                0.5 - 0.3 * dy + 0.01 * self._noise.normal()
            )
        opening = self._open_base + 0.04 * e * self.arousal + 0.08 * e * self.startle
        for side, skew in (("left", 0.01), ("right", -0.01), ("combined", 0.0)):
            v[_F[f"eye_openness_{side}"]] = (opening + skew) * (
                1.0 - closure
            ) + 0.02 * self._noise.normal()
        if closure > 0.3:
            v[_idx("eye_squeeze_left", "eye_squeeze_right")] += 0.2 * closure
        np.clip(v, _FACE_LO, _FACE_HI, out=v)
        return {"values": np.round(v, 5).tolist(), "eye_valid": closure < 0.7, "lip_valid": True}

    def occupancy(self) -> dict:
        return {
            "resolution": RESOLUTION,
            "width": MAP_WIDTH,
            "height": MAP_HEIGHT,
            "origin": {"x": 0.0, "y": 0.0, "yaw": 0.0},
            "data": self.map.occupancy_list,
        }

    def goal(self) -> dict:
        if self.goal_xy is None:
            raise RuntimeError("no task has started")
        return {"x": self.goal_xy[0], "y": self.goal_xy[1]}
