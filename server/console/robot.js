// The robot card: what the session's robot client (role "robot", docs/robot.md) reports in its
// latest `robot_status`, which the server forwards in every `world` snapshot as `robot` (null
// while no robot is connected). The light is a lamp with its colour named in words, never
// colour alone.

// A status the console has not seen renewed for this long (real time) is stale: a robot sends
// one at least every second.
export const ROBOT_STALE_MS = 3000;
// The session is paused but the robot's light stays green for this long: a fault to show (a
// robot reports at once on every change, so a longer mismatch is not a message in flight).
const MISMATCH_MS = 1500;

const $ = (id) => document.getElementById(id);
const LIGHTS = { red: "Red: the robot is stopped", green: "Green: the robot may move" };

function metres(value) {
  return value === null || value === undefined ? "unknown" : `${value.toFixed(1)} m`;
}

export class RobotCard {
  constructor() {
    this.status = null;
    this.connected = false;
    this.seenAt = null; // performance.now() when this console first saw the current status
    this.mismatchSince = null;
  }

  // One snapshot: the robot's status (or null) and whether a robot client is connected.
  update(status, connected, nowMs = performance.now()) {
    // A status is new when its client time is: a robot that stopped reporting repeats nothing.
    if (!status) this.seenAt = null;
    else if (!this.status || status.t !== this.status.t) this.seenAt = nowMs;
    this.status = status ?? null;
    this.connected = connected;
  }

  ageMs(nowMs = performance.now()) {
    return this.seenAt === null ? null : nowMs - this.seenAt;
  }

  // `phase`: the session's phase, to tell a light that disagrees with it.
  render(phase, nowMs = performance.now()) {
    const card = $("robot-card");
    const s = this.status;
    const state = !s ? (this.connected ? "waiting" : "none")
      : this.ageMs(nowMs) > ROBOT_STALE_MS ? "stale" : "ok";
    card.dataset.state = state;
    $("robot-none").hidden = Boolean(s);
    $("robot-body").hidden = !s;
    if (!s) {
      $("robot-none").textContent = this.connected
        ? "The robot is connected and has not reported its status yet."
        : "No robot connected.";
      $("robot-age").textContent = "";
      this.mismatchSince = null;
      return;
    }
    const age = this.ageMs(nowMs);
    const lamp = $("robot-lamp");
    lamp.dataset.light = s.light;
    const label = LIGHTS[s.light] ?? s.light;
    if ($("robot-light").textContent !== label) $("robot-light").textContent = label;
    $("robot-behaviour").textContent = s.behaviour ?? "none yet";
    $("robot-paused").textContent = s.paused ? "yes" : "no";
    $("robot-task").textContent = s.task_index < 0 ? "none yet" : String(s.task_index + 1);
    $("robot-start").textContent = metres(s.distance_to_start);
    $("robot-goal").textContent = metres(s.distance_to_goal);
    $("robot-distance").textContent = s.distance_to_start !== null
      ? `Robot ${s.distance_to_start.toFixed(1)} m from the start`
        + (s.distance_to_goal !== null ? `, ${s.distance_to_goal.toFixed(1)} m from the goal` : "")
      : s.task_index < 0 ? "The robot reports how far it is from the start once a task starts."
        : "The robot does not know where it is yet (no pose).";
    $("robot-age").textContent = `status ${(age / 1000).toFixed(1)} s old`;

    const paused = phase === "paused" || phase === "prompting";
    if (paused && s.light === "green") this.mismatchSince ??= nowMs;
    else this.mismatchSince = null;
    const flags = [];
    if (state === "stale") {
      flags.push(`No status from the robot for ${(age / 1000).toFixed(1)} s: the light and the `
        + "distances shown are from then.");
    }
    if (this.mismatchSince !== null && nowMs - this.mismatchSince > MISMATCH_MS) {
      flags.push("The session is paused but the robot's light is green.");
    }
    const flag = $("robot-flag");
    flag.hidden = !flags.length;
    const text = flags.join(" ");
    if (flag.textContent !== text) flag.textContent = text;
  }
}
