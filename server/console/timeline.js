// The session timeline: behaviour segments, pauses, prompts with their answers, notes and controls,
// as a strip over the session's server time and as a list (newest first).
//
// Two sources feed it. The live `log` messages carry the engine's effects, exact. For what happened
// before this console connected, the server serves the event log (inputs: start, answers, controls,
// notes) and the prompt records, but not the effects; so behaviour switches from before are
// reconstructed from the prompts (a before-prompt sits `before_s` of active time ahead of its switch,
// an after-prompt `after_s` behind it) and marked as such.

const S = 1e9;
const BEHAVIOUR_COLOURS = { nav_stack: "#3b7dd8", spinning: "#e08a00", wrong_way: "#8e44ad" };
const SPARE = ["#2a9d8f", "#c2185b", "#6d8b00", "#795548"];

export function behaviourColour(name) {
  if (BEHAVIOUR_COLOURS[name]) return BEHAVIOUR_COLOURS[name];
  let h = 0;
  for (const c of name || "") h = (h * 31 + c.charCodeAt(0)) >>> 0;
  return SPARE[h % SPARE.length];
}

export function clockText(ns) {
  const s = Math.max(0, Math.floor(ns / S));
  const h = Math.floor(s / 3600);
  const m = Math.floor((s % 3600) / 60);
  const sec = String(s % 60).padStart(2, "0");
  return h ? `${h}:${String(m).padStart(2, "0")}:${sec}` : `${m}:${sec}`;
}

export class Timeline {
  constructor({ strip, axis, list, derivedNote }) {
    this.el = { strip, axis, list, derivedNote };
    this.reset();
  }

  reset() {
    this.start = null; // server time the session started
    this.end = null;
    this.items = new Map(); // key -> { at, kind, text, cls }
    this.segments = new Map(); // key -> { at, taskIndex, behaviour, derived }
    this.stops = new Map(); // key -> at: a task or the session ended (a segment stops there)
    this.pauses = new Map(); // key -> { from, to, prompt }
    this.prompts = new Map(); // id -> outcome, for marker colours
    this.openPause = null; // key of the pause in progress (live)
    this.liveSince = null; // server time of the first live message
  }

  item(key, at, kind, text, cls = kind) {
    if (!this.items.has(key)) this.items.set(key, { at, kind, text, cls });
  }

  // -- history (REST) -------------------------------------------------------------------------

  // `now`: { behaviour, taskIndex } of the live state, if any (the behaviour of a task that has
  // had no prompt yet). Everything else comes from the server's records: each prompt carries the
  // task time of the switch it brackets (`switch_at_ns`) and the behaviours on either side.
  loadHistory(events, prompts, now = {}) {
    const frozen = [];
    const goals = new Map(); // task index -> server time its goal was reached
    let xpStart = null;
    const firstPrompt = [...prompts].filter((p) => p.task_index === 0)
      .sort((a, b) => a.due_ns - b.due_ns)[0];
    const firstBehaviour = firstPrompt?.from_behaviour
      ?? (now.taskIndex === 0 ? now.behaviour : null);
    for (const e of events) {
      const p = e.payload || {};
      switch (e.kind) {
        case "start":
          this.start ??= e.at_ns;
          this.item(`task:0`, e.at_ns, "task", "Session started: task 1");
          if (firstBehaviour) this.segment(`seg:0:0`, e.at_ns, 0, firstBehaviour, false);
          break;
        case "pause":
          xpStart = e.at_ns;
          this.pauses.set(`xp:${e.at_ns}`, { from: e.at_ns, to: null, prompt: null });
          this.item(`xp:${e.at_ns}`, e.at_ns, "pause", "Paused by the experimenter");
          break;
        case "resume":
          if (xpStart !== null) {
            this.pauses.get(`xp:${xpStart}`).to = e.at_ns;
            frozen.push([xpStart, e.at_ns]);
            xpStart = null;
          }
          this.item(`resume:${e.at_ns}`, e.at_ns, "resume", "Resumed");
          break;
        case "next_task":
          this.item(`next:${e.at_ns}`, e.at_ns, "control", "Next task (experimenter)");
          break;
        case "goal_reached":
          goals.set(p.task_index, e.at_ns);
          this.item(`goal:${p.task_index}`, e.at_ns, "task", `Goal of task ${p.task_index + 1} reached`);
          break;
        case "end": case "abort":
          this.end = e.at_ns;
          this.stops.set(`end`, e.at_ns);
          this.item(`end`, e.at_ns, "end", e.kind === "end" ? "Session ended by the experimenter"
            : "Session aborted");
          break;
        case "tick": case "presence": case "answer": case "skip":
          break; // ticks and presence are bookkeeping; answers and skips come with the prompts
        default:
          if (!e.engine) this.note(e.at_ns, e.kind, p.text ?? e.kind);
      }
    }
    if (xpStart !== null) frozen.push([xpStart, Infinity]);
    for (const p of prompts) {
      this.prompt(p);
      frozen.push([p.due_ns, p.closed_at_ns ?? Infinity]);
    }
    this.reconstructSwitches(prompts, frozen, goals);
  }

  prompt(p) {
    this.prompts.set(p.prompt_id, p.outcome);
    this.pauses.set(`prompt:${p.prompt_id}`, { from: p.due_ns, to: p.closed_at_ns, prompt: p.prompt_id });
    this.item(`open:${p.prompt_id}`, p.due_ns, "prompt",
      `Prompt ${p.prompt_id} (${p.phase} ${p.from_behaviour} → ${p.to_behaviour}, task ${p.task_index + 1})`);
    if (p.outcome) {
      const ratings = p.answers.map((a) => `${a.question_id} ${a.rating}`).join(", ");
      this.item(`close:${p.prompt_id}`, p.closed_at_ns, `closed-${p.outcome}`,
        `Prompt ${p.prompt_id} ${p.outcome}${ratings ? `: ${ratings}` : ""}`);
    }
  }

  reconstructSwitches(prompts, frozen, goals) {
    frozen.sort((a, b) => a[0] - b[0]);
    const seen = new Set();
    const byDue = [...prompts].sort((a, b) => a.due_ns - b.due_ns);
    const firstOfTask = new Map();
    for (const p of byDue) if (!firstOfTask.has(p.task_index)) firstOfTask.set(p.task_index, p);
    // A later task began where its first prompt's task time runs back to, with the behaviour that
    // prompt switches out of (every switch has a before-pause: the first prompt is the first
    // switch's). The task before it stopped when its goal was reached, or then.
    for (const [task, p] of firstOfTask) {
      if (task === 0) continue;
      const at = runningBack(p.due_ns, p.t_ns, frozen);
      this.stops.set(`derived-stop:${task - 1}`, Math.min(at, goals.get(task - 1) ?? at));
      this.segment(`derived:${task}:start`, at, task, p.from_behaviour, true);
    }
    for (const p of byDue) {
      const key = `${p.task_index}:${p.switch_at_ns}`;
      if (seen.has(key)) continue;
      let at;
      if (p.phase === "after") at = runningBack(p.due_ns, p.t_ns - p.switch_at_ns, frozen);
      else if (p.closed_at_ns) at = runningForward(p.closed_at_ns, p.switch_at_ns - p.t_ns, frozen);
      else continue; // the switch is still ahead
      if (!Number.isFinite(at)) continue; // it comes after a pause that is still open
      seen.add(key);
      this.segment(`derived:${key}`, at, p.task_index, p.to_behaviour, true);
    }
  }

  // -- live (websocket log) ---------------------------------------------------------------------

  live(msg) {
    const d = msg.data || {};
    this.liveSince ??= msg.at;
    switch (msg.kind) {
      case "task_started":
        this.start ??= msg.at;
        this.item(`task:${d.task_index}`, msg.at, "task", `Task ${d.task_index + 1} (${d.name}) started`);
        break;
      case "behaviour":
        this.segment(`seg:${d.task_index}:${d.segment}`, msg.at, d.task_index, d.behaviour, false);
        if (d.previous) {
          this.item(`beh:${d.task_index}:${d.segment}`, msg.at, "behaviour",
            `Behaviour ${d.previous} → ${d.behaviour}`);
        }
        break;
      case "pause": {
        const key = d.prompt ? `prompt:${d.prompt.id}` : `xp:${msg.at}`;
        this.pauses.set(key, { from: msg.at, to: null, prompt: d.prompt?.id ?? null });
        this.openPause = key;
        if (d.prompt) {
          this.prompts.set(d.prompt.id, null);
          this.item(`open:${d.prompt.id}`, msg.at, "prompt", `Prompt ${d.prompt.id} (${d.prompt.phase} `
            + `${d.prompt.from_behaviour} → ${d.prompt.to_behaviour}, task ${d.prompt.task_index + 1})`);
        } else {
          this.item(key, msg.at, "pause", "Paused by the experimenter");
        }
        break;
      }
      case "prompt_closed": {
        this.prompts.set(d.prompt_id, d.outcome);
        const ratings = d.ratings ? Object.entries(d.ratings).map(([q, r]) => `${q} ${r}`).join(", ") : "";
        this.item(`close:${d.prompt_id}`, msg.at, `closed-${d.outcome}`,
          `Prompt ${d.prompt_id} ${d.outcome}${ratings ? `: ${ratings}` : ""}`);
        this.closePause(msg.at);
        break;
      }
      case "resume":
        if (this.openPause?.startsWith("xp:")) this.item(`resume:${msg.at}`, msg.at, "resume", "Resumed");
        this.closePause(msg.at);
        break;
      case "task_ended":
        this.closePause(msg.at);
        this.stops.set(`task:${d.task_index}`, msg.at);
        this.item(`task-end:${d.task_index}`, msg.at, "task",
          `Task ${d.task_index + 1} ended (${d.reason.replace(/_/g, " ")})`);
        break;
      case "session_ended":
        this.closePause(msg.at);
        this.end = msg.at;
        this.stops.set("end", msg.at);
        this.item("end", msg.at, "end", `Session ended (${d.reason})`);
        break;
      default: // server notes: note, client_connected, client_disconnected, recovered
        this.note(msg.at, msg.kind, d.text ?? msg.kind);
    }
  }

  closePause(at) {
    if (this.openPause && this.pauses.has(this.openPause)) this.pauses.get(this.openPause).to ??= at;
    this.openPause = null;
  }

  segment(key, at, taskIndex, behaviour, derived) {
    // A reconstructed switch is only needed for the time before the live log began.
    if (derived && this.liveSince !== null && at >= this.liveSince) return;
    if (!this.segments.has(key)) this.segments.set(key, { at, taskIndex, behaviour, derived });
  }

  note(at, kind, text) {
    const cls = kind === "note" ? "note" : "server";
    this.item(`${kind}:${at}:${text}`, at, cls, text, cls);
  }

  // -- drawing ----------------------------------------------------------------------------------

  render(now) {
    const { strip, axis, list, derivedNote } = this.el;
    const start = this.start;
    const end = this.end ?? now;
    const derived = [...this.segments.values()].filter((s) => s.derived).length;
    derivedNote.hidden = !derived;
    derivedNote.textContent = derived ? `${derived} behaviour segment(s) from before this console `
      + "connected are reconstructed from the prompts (the server does not serve the engine's effects)." : "";
    if (start === null || end === null || end <= start) {
      strip.replaceChildren();
      axis.replaceChildren();
    } else {
      const span = end - start;
      const pct = (t) => `${(100 * Math.min(Math.max(t - start, 0), span)) / span}%`;
      const width = (a, b) => `${(100 * Math.max(0, Math.min(b, end) - Math.max(a, start))) / span}%`;
      const nodes = [];
      const segs = [...this.segments.values()].sort((a, b) => a.at - b.at);
      const stops = [...this.stops.values()].sort((a, b) => a - b);
      segs.forEach((s, k) => {
        const nextSeg = segs[k + 1]?.at ?? Infinity;
        const stop = stops.find((t) => t >= s.at) ?? Infinity;
        const to = Math.min(nextSeg, stop, end);
        const div = el("div", "seg");
        div.style.left = pct(s.at);
        div.style.width = width(s.at, to);
        div.style.background = behaviourColour(s.behaviour);
        if (s.derived) div.classList.add("derived");
        div.title = `${s.behaviour} (task ${s.taskIndex + 1})`;
        div.textContent = s.behaviour;
        nodes.push(div);
      });
      for (const p of this.pauses.values()) {
        const div = el("div", p.prompt ? "pause" : "pause xp");
        div.style.left = pct(p.from);
        div.style.width = width(p.from, p.to ?? end);
        nodes.push(div);
      }
      for (const [id, outcome] of this.prompts) {
        const pause = this.pauses.get(`prompt:${id}`);
        if (!pause) continue;
        const div = el("div", `mark prompt-mark ${outcome ?? "open"}`);
        div.style.left = pct(pause.from);
        div.title = `${id}: ${outcome ?? "open"}`;
        nodes.push(div);
      }
      for (const it of this.items.values()) {
        if (it.cls !== "note") continue;
        const div = el("div", "mark note-mark");
        div.style.left = pct(it.at);
        div.title = it.text;
        nodes.push(div);
      }
      strip.replaceChildren(...nodes);
      const ticks = [];
      for (let k = 0; k <= 4; k++) {
        const t = el("span", "tick");
        t.style.left = `${25 * k}%`;
        t.textContent = clockText((span * k) / 4);
        ticks.push(t);
      }
      axis.replaceChildren(...ticks);
    }
    const items = [...this.items.values()].sort((a, b) => b.at - a.at);
    if (list.childElementCount !== items.length || list.dataset.top !== String(items[0]?.at)) {
      list.replaceChildren(...items.map((it) => {
        const li = el("li", it.cls);
        li.dataset.kind = it.kind;
        const time = el("time", "when");
        time.dateTime = new Date(it.at / 1e6).toISOString();
        time.textContent = start !== null ? `+${clockText(it.at - start)}` : "";
        time.title = new Date(it.at / 1e6).toLocaleString();
        const text = el("span", "what");
        text.textContent = it.text;
        li.append(time, " ", text);
        return li;
      }));
      list.dataset.top = String(items[0]?.at);
    }
  }
}

function el(tag, cls) {
  const node = document.createElement(tag);
  if (cls) node.className = cls;
  return node;
}

// Wall time `active` ns of running time after `from`, skipping frozen intervals [a, b].
export function runningForward(from, active, frozen) {
  let t = from;
  let left = active;
  for (const [a, b] of frozen) {
    if (b <= t) continue;
    if (a >= t + left) break;
    if (a > t) { left -= a - t; }
    t = Math.max(t, b);
  }
  return t + left;
}

// Wall time `active` ns of running time before `to`, skipping frozen intervals.
export function runningBack(to, active, frozen) {
  let t = to;
  let left = active;
  for (const [a, b] of [...frozen].reverse()) {
    if (a >= t) continue;
    if (b <= t - left) break;
    if (b < t) { left -= t - b; }
    t = Math.min(t, a);
  }
  return t - left;
}
