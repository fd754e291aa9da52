// The countdown to the next pause, computed the way the engine schedules it (docs/protocol.md,
// "A task's schedule"; protocol/engine.py `_Step._points`), from the study's numbers and where the
// current behaviour segment began. Times are nanoseconds of *task active time*: pauses freeze it.
//
// Where the segment began comes from the engine's own `behaviour` effects on the live log
// (exact: they carry `t`, the task time of the switch, and `active`, the session time), or, for a
// console opened mid-task, from the last prompt of the task (`t_ns` and `active_ns` of a prompt
// fix the switch it brackets: before-pauses sit `before_s` ahead of it, after-pauses `after_s`
// behind). A console opened in a task that has had no prompt yet and is not the first cannot know
// when that task started; it says so until the next switch arrives.

const S = 1e9;

// A segment: { taskIndex, taskStartActive, segmentStart, behaviour, afterPending, beforePending }.

export function segmentFromBehaviour(effect) {
  return {
    taskIndex: effect.task_index,
    taskStartActive: effect.active - effect.t,
    segmentStart: effect.t,
    behaviour: effect.behaviour,
    afterPending: effect.previous !== null && effect.previous !== undefined,
    beforePending: true,
  };
}

// A prompt opened (pause effect): the pause it was is no longer pending.
export function afterPause(segment, prompt) {
  if (!segment || !prompt || prompt.task_index !== segment.taskIndex) return segment;
  return prompt.phase === "after" ? { ...segment, afterPending: false }
    : { ...segment, beforePending: false };
}

// From the REST prompt records of the current task (console opened mid-task).
export function segmentFromPrompts(schedule, prompts, taskIndex, taskNowOf) {
  const own = prompts.filter((p) => p.task_index === taskIndex)
    .sort((a, b) => a.opened_at_ns - b.opened_at_ns);
  if (!own.length) {
    if (taskIndex !== 0) return null; // when this task started is not known here
    return { taskIndex, taskStartActive: 0, segmentStart: 0, behaviour: schedule.firstBehaviour,
      afterPending: false, beforePending: true };
  }
  const last = own[own.length - 1];
  const taskStartActive = last.active_ns - last.t_ns;
  const base = { taskIndex, taskStartActive };
  if (last.phase === "after") {
    return { ...base, segmentStart: last.t_ns - schedule.afterS * S, behaviour: last.to_behaviour,
      afterPending: false, beforePending: true };
  }
  const switchAt = last.t_ns + schedule.beforeS * S;
  if (taskNowOf(taskStartActive) < switchAt) { // still before the switch this prompt announced
    const duration = (schedule.behaviours[last.from_behaviour] ?? 0) * S;
    return { ...base, segmentStart: switchAt - duration, behaviour: last.from_behaviour,
      afterPending: false, beforePending: false };
  }
  return { ...base, segmentStart: switchAt, behaviour: last.to_behaviour, afterPending: true,
    beforePending: true };
}

// The next pause after task time `taskNow`: { kind: "before"|"after", at } in task ns, or
// { kind: "limit", at } when the task's time limit comes first, or null when none will come.
export function nextPause(schedule, segment, taskNow) {
  if (!segment) return null;
  const durationS = schedule.behaviours[segment.behaviour];
  if (durationS === undefined) return null;
  const end = segment.segmentStart + durationS * S;
  const hasNext = (schedule.transitions[segment.behaviour] ?? []).length > 0;
  const candidates = [];
  if (segment.afterPending) candidates.push({ kind: "after", at: segment.segmentStart + schedule.afterS * S });
  if (hasNext) {
    // The before-pause of this switch, or, once it is past, the after-pause of the next segment.
    candidates.push(segment.beforePending ? { kind: "before", at: end - schedule.beforeS * S }
      : { kind: "after", at: end + schedule.afterS * S, nextSegment: true });
  }
  const upcoming = candidates.filter((c) => c.at >= taskNow - 1e6).sort((a, b) => a.at - b.at);
  const limitS = schedule.tasks[segment.taskIndex]?.max_duration_s;
  const limit = limitS === undefined ? null : { kind: "limit", at: limitS * S };
  const next = upcoming[0] ?? null;
  if (limit && (!next || limit.at <= next.at)) return limit;
  return next;
}

// When task `taskIndex` (> 0) began, in server time, from the event log. With "auto" advance a
// task starts the moment the previous one ends, by its goal (`goal_reached`) or the experimenter
// (`next_task`); a goal reached during a pause ends the task when the pause closes. A task ended by
// its time limit leaves no event that says so (the tick that did it is not told apart): null then.
export function taskStartWall(events, prompts, taskIndex) {
  let at = null;
  for (const e of events) {
    if ((e.kind === "goal_reached" && e.payload?.task_index === taskIndex - 1) || e.kind === "next_task") {
      at = e.at_ns;
    }
  }
  if (at === null) return null;
  // An event older than the previous task's last prompt cannot have started this task.
  if (prompts.some((p) => p.task_index < taskIndex && p.opened_at_ns > at)) return null;
  const open = prompts.find((p) => p.due_ns <= at && (p.closed_at_ns ?? Infinity) > at);
  if (open) return open.closed_at_ns ?? null;
  for (const [from, to] of experimenterPauses(events)) {
    if (from <= at && to > at) return Number.isFinite(to) ? to : null;
  }
  return at;
}

// [pause, resume] server times of the experimenter's pauses (an open one ends at Infinity).
export function experimenterPauses(events) {
  const out = [];
  let from = null;
  for (const e of events) {
    if (e.kind === "pause") from = e.at_ns;
    else if (e.kind === "resume" && from !== null) { out.push([from, e.at_ns]); from = null; }
  }
  if (from !== null) out.push([from, Infinity]);
  return out;
}
