// The experimenter console: studies, sessions, and one live session page. REST for reading and
// acting (docs/server.md); a websocket in the "console" role for live state, the timeline and the
// 10 Hz world snapshot (docs/wire-protocol.md). Plain ES modules, no build step, no third-party code.

import { api, ApiError, auth } from "./api.js";
import {
  afterPause, experimenterPauses, nextPause, segmentFromBehaviour, segmentFromPrompts, taskStartWall,
} from "./schedule.js";
import { issueLine, scanToml, studySchedule } from "./toml.js";
import { Timeline, behaviourColour, clockText, runningBetween } from "./timeline.js";
import { TopDownView } from "./topdown.js";
import { runExport } from "./export.js";
import { PredictionStrip } from "./prediction.js";

const $ = (id) => document.getElementById(id);
const S = 1e9;
const VIEWS = ["login", "sessions", "studies", "session"];
const ON_CHANGE_KINDS = new Set(["occupancy", "goal"]); // sent once per task or on change
const PHASE_LABELS = {
  idle: "Not started", running: "Running", prompting: "Prompt open: paused",
  paused: "Paused by the experimenter", between_tasks: "Between tasks", ended: "Ended",
};
// Which controls the engine accepts in which phase (protocol/engine.py TRANSITIONS).
const ALLOWED = {
  start: ["idle"], pause: ["running"], resume: ["paused"], skip: ["prompting"],
  "next-task": ["running", "prompting", "paused", "between_tasks"],
  end: ["idle", "running", "prompting", "paused", "between_tasks"],
  abort: ["idle", "running", "prompting", "paused", "between_tasks"],
};
const ERRORS = {
  prompt_not_open: "No prompt is open.", session_ended: "The session has ended.",
  session_not_found: "No such session.", study_not_found: "No such study.",
};

let page = null; // the open SessionPage
let listTimer = null;
const serverInfo = { timeScale: 1 }; // from /api/health

// ------------------------------------------------------------------------------ small helpers

function h(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") node.className = v;
    else if (k === "dataset") Object.assign(node.dataset, v);
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v === true ? "" : v);
  }
  node.append(...children.flat().filter((c) => c !== undefined && c !== null));
  return node;
}

function errorText(error) {
  if (error instanceof ApiError) {
    const d = error.detail;
    if (typeof d === "string") {
      if (ERRORS[d]) return ERRORS[d];
      const m = /^not_allowed_while_(.+)$/.exec(d);
      if (m) return `Not possible while the session is ${PHASE_LABELS[m[1]]?.toLowerCase() ?? m[1]}.`;
      return d;
    }
    if (Array.isArray(d)) return d.map((x) => x.msg ?? JSON.stringify(x)).join("; "); // FastAPI's 422
    return error.message;
  }
  return error?.message ?? String(error);
}

function seconds(ns, digits = 1) {
  return `${(ns / S).toFixed(digits)} s`;
}

function ms(value, digits = 1) {
  return value === null || value === undefined ? "–" : `${Number(value).toFixed(digits)} ms`;
}

function shortDate(iso) {
  const d = new Date(iso);
  return d.toDateString() === new Date().toDateString()
    ? d.toLocaleTimeString([], { hour: "2-digit", minute: "2-digit" })
    : d.toLocaleDateString([], { month: "short", day: "numeric", hour: "2-digit", minute: "2-digit" });
}

function show(view) {
  for (const v of VIEWS) $(`view-${v}`).hidden = v !== view;
  $("main-nav").hidden = view === "login";
  $("logout").hidden = view === "login";
  for (const a of document.querySelectorAll("[data-nav]")) {
    const current = a.dataset.nav === view || (view === "session" && a.dataset.nav === "sessions");
    if (current) a.setAttribute("aria-current", "page"); else a.removeAttribute("aria-current");
  }
}

// Confirmation in the page (not window.confirm): keyboard-usable, styled, and testable.
function confirmAction(text, label) {
  const dialog = $("confirm-dialog");
  $("confirm-text").textContent = text;
  $("confirm-ok").textContent = label || "Confirm";
  return new Promise((resolve) => {
    dialog.returnValue = "cancel";
    dialog.addEventListener("close", () => resolve(dialog.returnValue === "ok"), { once: true });
    dialog.showModal();
  });
}

// ------------------------------------------------------------------------------ log-in

auth.onUnauthorized = () => {
  auth.token = null;
  route();
};

$("login-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const token = $("login-token").value.trim();
  $("login-error").textContent = "";
  try {
    await api("GET", "/api/sessions", undefined, { token });
  } catch (error) {
    $("login-error").textContent = error instanceof ApiError && error.status === 401
      ? "That token was not accepted." : `Cannot reach the server: ${errorText(error)}`;
    return;
  }
  auth.token = token;
  $("login-token").value = "";
  if (!location.hash || location.hash === "#login") location.hash = "#sessions";
  else route();
});

$("logout").addEventListener("click", () => {
  auth.token = null;
  location.hash = "#login";
  route();
});

// ------------------------------------------------------------------------------ sessions list

const PHASE_RANK = { running: 0, prompting: 0, paused: 0, between_tasks: 0, idle: 1, ended: 2 };

async function loadSessions() {
  const [studies, sessions] = await Promise.all([api("GET", "/api/studies"), api("GET", "/api/sessions")]);
  const select = $("create-study");
  const chosen = select.value || "default";
  select.replaceChildren(...studies.map((s) => new Option(`${s.name} (${s.id})`, s.id)));
  select.value = studies.some((s) => s.id === chosen) ? chosen : studies[0]?.id ?? "";
  const names = Object.fromEntries(studies.map((s) => [s.id, s.name]));
  const phaseOf = (s) => s.state?.phase ?? s.status;
  // Running sessions first (the server puts ended ones last; live ones go above idle ones here).
  sessions.sort((a, b) => (PHASE_RANK[phaseOf(a)] ?? 1) - (PHASE_RANK[phaseOf(b)] ?? 1)
    || new Date(b.created_at) - new Date(a.created_at));
  $("session-list").replaceChildren(...sessions.map((s) => {
    const phase = phaseOf(s);
    const st = s.state;
    return h("tr", { dataset: { session: s.id, phase } },
      h("td", {}, h("a", { href: `#session/${s.id}` }, s.id)),
      h("td", {}, s.participant.code),
      h("td", {}, names[s.study_id] ?? s.study_id),
      h("td", {}, s.mode === "vr" ? "VR" : "Real"),
      h("td", {}, h("span", { class: `badge phase-${phase}` },
        phase === "ended" ? `Ended (${s.ended_reason ?? "?"})` : PHASE_LABELS[phase] ?? phase)),
      h("td", {}, st && st.task_index >= 0 ? `${st.task_index + 1} of ${st.task_count}` : "–"),
      h("td", { class: "num" }, st ? String(st.prompts_answered) : "–"),
      h("td", {}, shortDate(s.created_at)));
  }));
  $("sessions-empty").hidden = sessions.length > 0;
  $("sessions-updated").textContent = `updated ${new Date().toLocaleTimeString()}`;
}

function startListPolling() {
  stopListPolling();
  const tick = () => loadSessions().catch((e) => { $("create-error").textContent = errorText(e); });
  tick();
  listTimer = setInterval(tick, 3000); // several sessions run at once: keep their states fresh
}

function stopListPolling() {
  if (listTimer) clearInterval(listTimer);
  listTimer = null;
}

$("create-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  $("create-error").textContent = "";
  const body = { study_id: $("create-study").value, mode: $("create-mode").value };
  const code = $("create-code").value.trim();
  if (code) body.participant_code = code;
  try {
    const session = await api("POST", "/api/sessions", body);
    $("create-code").value = "";
    location.hash = `#session/${session.id}`;
  } catch (error) {
    $("create-error").textContent = `Could not create the session: ${errorText(error)}`;
  }
});

// ------------------------------------------------------------------------------ studies

const editor = { issues: [], known: new Set() };

async function loadStudies() {
  const studies = await api("GET", "/api/studies");
  editor.known = new Set(studies.map((s) => s.id));
  $("study-list").replaceChildren(...studies.map((s) => h("li", {},
    h("button", { type: "button", class: "link", onclick: () => openStudy(s.id) },
      h("strong", {}, s.name), h("span", { class: "hint" }, ` ${s.id}`)),
    h("span", { class: "hint" }, ` uploaded ${new Date(s.created_at).toLocaleString()}`))));
  if (!$("editor-text").value) await openStudy("default", true, false);
}

async function openStudy(id, asTemplate = false, focus = true) {
  const study = await api("GET", `/api/studies/${encodeURIComponent(id)}`);
  setEditorText(study.toml);
  $("editor-source").textContent = asTemplate ? `template: ${study.name}` : `from ${study.id} (${study.name})`;
  $("study-result").textContent = "";
  showIssues([]);
  if (focus) $("editor-text").focus();
}

function setEditorText(text) {
  $("editor-text").value = text;
  $("editor-text").scrollTop = 0;
  renderGutter();
}

function renderGutter() {
  const text = $("editor-text").value;
  const count = text.split("\n").length;
  const bad = new Map();
  for (const issue of editor.issues) {
    if (!issue.stale) bad.set(issue.line, [...(bad.get(issue.line) ?? []), issue.message]);
  }
  const gutter = $("editor-gutter");
  gutter.replaceChildren(...Array.from({ length: count }, (_, k) => {
    const n = k + 1;
    const span = h("span", { class: bad.has(n) ? "bad" : undefined, title: bad.get(n)?.join("\n") },
      bad.has(n) ? `! ${n}` : String(n));
    return [span, "\n"];
  }).flat());
  syncScroll();
  renderMarks(bad);
}

// Each issue's message sits on its own line of the file, at the right edge of the editor.
function renderMarks(bad) {
  const box = document.querySelector(".editor");
  box.querySelector(".marks")?.remove();
  if (!bad.size) return;
  const area = $("editor-text");
  const style = getComputedStyle(area);
  const lineHeight = parseFloat(style.lineHeight);
  const top = parseFloat(style.paddingTop) + area.offsetTop;
  const marks = h("div", { class: "marks", "aria-hidden": "true" });
  for (const [line, messages] of bad) {
    const band = h("div", { class: "mark-line" }, h("span", {}, messages.join(" · ")));
    band.style.top = `${top + (line - 1) * lineHeight}px`;
    band.style.height = `${lineHeight}px`;
    marks.append(band);
  }
  marks.style.transform = `translateY(${-area.scrollTop}px)`;
  box.append(marks);
}

function syncScroll() {
  const area = $("editor-text");
  $("editor-gutter").scrollTop = area.scrollTop;
  const marks = document.querySelector(".editor .marks");
  if (marks) marks.style.transform = `translateY(${-area.scrollTop}px)`;
}

function showIssues(issues) {
  editor.issues = issues;
  const box = $("study-issues-box");
  box.hidden = issues.length === 0;
  $("editor-text").setAttribute("aria-invalid", issues.length ? "true" : "false");
  $("study-issues").replaceChildren(...issues.map((issue) => h("li", { class: issue.stale ? "stale" : "" },
    h("button", { type: "button", class: "link", onclick: () => selectLine(issue.line) },
      `Line ${issue.line}`),
    " ", h("code", {}, issue.field), issue.exact ? "" : h("span", { class: "hint" }, " (not in the file: shown at its table)"),
    ": ", issue.message)));
  renderGutter();
}

function selectLine(line) {
  const area = $("editor-text");
  const lines = area.value.split("\n");
  const start = lines.slice(0, line - 1).reduce((n, l) => n + l.length + 1, 0);
  area.focus();
  area.setSelectionRange(start, start + (lines[line - 1]?.length ?? 0));
  const lineHeight = parseFloat(getComputedStyle(area).lineHeight);
  area.scrollTop = Math.max(0, (line - 4) * lineHeight);
  syncScroll();
}

$("editor-text").addEventListener("scroll", syncScroll);
$("editor-text").addEventListener("input", () => {
  // Line numbers of earlier issues may no longer match: keep the list, drop the marks.
  if (editor.issues.some((i) => !i.stale)) {
    editor.issues = editor.issues.map((i) => ({ ...i, stale: true }));
    showIssues(editor.issues);
  } else {
    renderGutter();
  }
});

$("study-new").addEventListener("click", () => openStudy("default", true));

$("study-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const text = $("editor-text").value;
  $("study-result").textContent = "";
  try {
    const study = await api("POST", "/api/studies", text, { text: true });
    showIssues([]);
    // Studies are content-addressed: the same file uploaded again is the same study.
    $("study-result").textContent = editor.known.has(study.id)
      ? `This exact file is already study ${study.id} (${study.name}).`
      : `Uploaded as ${study.id} (${study.name}).`;
    $("editor-source").textContent = `from ${study.id} (${study.name})`;
    await loadStudies();
  } catch (error) {
    if (error instanceof ApiError && error.status === 422 && error.detail?.error === "invalid_study") {
      const { lines } = scanToml(text);
      showIssues(error.detail.issues.map((i) => ({ ...i, ...issueLine(i.field, i.message, lines) }))
        .sort((a, b) => a.line - b.line));
      $("study-issues").querySelector("button")?.focus();
    } else {
      showIssues([]);
      $("study-result").textContent = "";
      $("study-issues-box").hidden = false;
      $("study-issues").replaceChildren(h("li", {}, `Upload failed: ${errorText(error)}`));
    }
  }
});

// ------------------------------------------------------------------------------ one session

class SessionPage {
  constructor(id) {
    this.id = id;
    this.closed = false;
    this.ws = null;
    this.retry = 0;
    this.session = null;
    this.schedule = null;
    this.state = null;
    this.segment = null; // the current behaviour segment, for the countdown
    this.prompts = [];
    this.clients = [];
    this.health = [];
    this.gapSeen = new Map(); // stream -> [gaps, when they last grew (ms)]
    this.mapVersion = 0;
    this.mapLoading = false;
    this.urls = [];
    this.timeScale = serverInfo.timeScale;
    this.clock = null; // { server, local }: the server clock, estimated from its messages
    this.pending = []; // live messages that arrive before the history is loaded
    this.historyLoaded = false;
    this.announced = "";
    this.view = new TopDownView($("topdown"));
    this.prediction = new PredictionStrip($("prediction"));
    this.view.span = Number($("view-span").value);
    this.view.headingUp = $("view-heading").checked;
    this.timeline = new Timeline({ strip: $("timeline-strip"), axis: $("timeline-axis"),
      list: $("timeline"), derivedNote: $("timeline-derived") });
    this.drawQueued = false;
    this.ticker = setInterval(() => this.tick(), 250);
  }

  now() {
    if (!this.clock) return null;
    return this.clock.server + (performance.now() - this.clock.local) * 1e6 * this.timeScale;
  }

  anchor(serverTime) {
    this.clock = { server: serverTime, local: performance.now() };
  }

  async open() {
    this.resetView();
    const session = await api("GET", `/api/sessions/${encodeURIComponent(this.id)}`);
    if (this.closed) return;
    this.session = session;
    this.timeScale = session.time_scale || serverInfo.timeScale;
    this.renderMeta();
    if (session.state) {
      this.anchor(session.state.at);
      this.renderState(session.state);
    } else {
      this.renderEnded(session);
    }
    try {
      // The session runs on its own snapshot of the study, whatever became of the study since.
      this.schedule = studySchedule(session.study_toml);
    } catch (error) {
      $("s-next-detail").textContent = `No countdown: the study could not be read (${errorText(error)}).`;
    }
    if (session.state) this.connect();
    await Promise.all([this.loadJoin(), this.loadHistory()]);
  }

  close() {
    this.closed = true;
    clearInterval(this.ticker);
    if (this.ws) { this.ws.onclose = null; this.ws.close(1000); }
    for (const url of this.urls) URL.revokeObjectURL(url);
  }

  resetView() {
    $("s-id").textContent = this.id;
    $("s-meta").textContent = "";
    for (const id of ["s-task", "s-behaviour", "s-active", "s-next"]) $(id).textContent = "–";
    $("s-phase").textContent = "–";
    $("s-phase").dataset.phase = "";
    $("s-next-detail").textContent = "";
    $("s-prompt-line").textContent = "none open";
    $("s-prompt-questions").replaceChildren();
    $("s-answered").textContent = "";
    $("action-error").textContent = "";
    $("note-error").textContent = "";
    $("client-list").replaceChildren();
    $("stream-list").replaceChildren();
    $("prompt-list").replaceChildren();
    $("timeline").replaceChildren();
    $("qr").removeAttribute("src");
    $("join-url").textContent = "";
    $("join-status").textContent = "";
    $("view-status").textContent = "";
    $("s-health").textContent = "Clients and streams: waiting for the first live update…";
    $("qr").hidden = true; // no broken-image box while the code loads
    $("join-status").textContent = "Loading the join link…";
    this.setLink("connecting", "connecting…");
    this.view.draw();
  }

  setLink(state, text) {
    $("s-link").dataset.state = state;
    $("s-link").textContent = text;
  }

  renderMeta() {
    const s = this.session;
    const scale = this.timeScale !== 1 ? ` · clock ×${this.timeScale}` : "";
    $("s-meta").textContent = `Participant ${s.participant.code} · ${s.mode === "vr" ? "VR" : "Real world"} · `
      + `study ${s.study_id} · seed ${s.seed}${scale}`;
    $("join-hint").textContent = s.mode === "real"
      ? "Scan with the pedestrian's phone: their questionnaire opens for this session."
      : "In VR the headset answers; the link is for a phone if one is used.";
    $("print-code").textContent = s.participant.code;
    $("print-session").textContent = s.id;
    $("print-study").textContent = s.study_id;
  }

  // -- history -------------------------------------------------------------------------------

  async loadHistory() {
    const [events, prompts] = await Promise.all([
      api("GET", `/api/sessions/${this.id}/events`), api("GET", `/api/sessions/${this.id}/prompts`)]);
    if (this.closed) return;
    this.timeline.loadHistory(events, prompts, this.schedule);
    // A server restart pauses a running session (docs/server.md, "Restarts"): say so.
    const lastPause = events.filter((e) => e.kind === "pause").at(-1);
    const lastRecovered = events.filter((e) => e.kind === "recovered").at(-1);
    const lastResume = events.filter((e) => e.kind === "resume").at(-1);
    this.pausedByRestart = Boolean(lastPause && lastRecovered && lastRecovered.seq > lastPause.seq
      && !(lastResume && lastResume.seq > lastPause.seq));
    if (this.state) this.renderState(this.state);
    if (this.session?.status === "ended" && !this.state && this.timeline.end === null) {
      // Ended on its own (the last task done) before this server started: end at the last record.
      const times = [...events.map((e) => e.at_ns), ...prompts.map((p) => p.closed_at_ns ?? p.due_ns)];
      if (times.length) this.timeline.end = Math.max(...times);
    }
    this.setPrompts(prompts);
    this.historyLoaded = true;
    for (const msg of this.pending.splice(0)) this.onMessage(msg);
    const s = this.state;
    if (this.segment && s && (this.segment.taskIndex !== s.task_index
        || (s.behaviour && this.segment.behaviour !== s.behaviour))) this.segment = null;
    if (!this.segment && this.schedule && s && s.task_index >= 0
        && s.phase !== "between_tasks" && s.phase !== "ended") {
      this.segment = segmentFromPrompts(this.schedule, prompts, s.task_index,
        (taskStart) => this.activeNow() - taskStart);
      if (!this.segment && s.task_index > 0) {
        // No prompt yet in this task: when it began comes from the event log.
        const started = taskStartWall(events, prompts, s.task_index);
        if (started !== null && started <= s.at) {
          const taskStartActive = s.active - runningBetween(started, s.at, experimenterPauses(events));
          this.segment = { taskIndex: s.task_index, taskStartActive, segmentStart: 0,
            behaviour: this.schedule.firstBehaviour, afterPending: false, beforePending: true };
        }
      }
      // A reconstruction that disagrees with the engine's own state is not shown.
      if (this.segment && s.behaviour && this.segment.behaviour !== s.behaviour) this.segment = null;
    }
    this.render();
  }

  async refreshPrompts() {
    if (this.promptsLoading) { this.promptsAgain = true; return; }
    this.promptsLoading = true;
    try {
      do {
        this.promptsAgain = false;
        this.setPrompts(await api("GET", `/api/sessions/${this.id}/prompts`));
      } while (this.promptsAgain && !this.closed);
    } catch (error) {
      $("action-error").textContent = `Prompts: ${errorText(error)}`;
    } finally {
      this.promptsLoading = false;
    }
  }

  setPrompts(prompts) {
    this.prompts = prompts;
    $("prompts-empty").hidden = prompts.length > 0;
    $("prompt-list").replaceChildren(...[...prompts].reverse().map((p) => {
      const ratings = p.answers.length
        ? h("ul", { class: "ratings" }, p.answers.map((a) => h("li", {}, `${a.question_id} `, h("strong", {}, String(a.rating)))))
        : (p.outcome ? "none" : h("span", { class: "hint" }, "waiting"));
      const took = p.closed_at_ns ? seconds(p.closed_at_ns - p.opened_at_ns) : "";
      return h("tr", { dataset: { prompt: p.prompt_id, outcome: p.outcome ?? "open" } },
        h("th", { scope: "row" }, p.prompt_id),
        h("td", {}, String(p.task_index + 1)),
        h("td", {}, p.phase),
        h("td", {}, h("span", { class: "beh", style: `--c:${behaviourColour(p.from_behaviour)}` }, p.from_behaviour),
          " → ", h("span", { class: "beh", style: `--c:${behaviourColour(p.to_behaviour)}` }, p.to_behaviour)),
        h("td", {}, h("span", { class: `badge outcome-${p.outcome ?? "open"}` }, p.outcome ?? "open")),
        h("td", {}, ratings),
        h("td", { class: "num" }, took));
    }));
    this.renderPromptBox();
  }

  // -- live ----------------------------------------------------------------------------------

  connect() {
    if (this.closed) return;
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const ws = new WebSocket(`${scheme}://${location.host}/ws?session=${encodeURIComponent(this.id)}`);
    this.ws = ws;
    ws.onopen = () => ws.send(JSON.stringify({ type: "hello", version: 1, role: "console",
      token: auth.token, client: "console/1.0" }));
    ws.onmessage = (event) => {
      let msg;
      try { msg = JSON.parse(event.data); } catch { return; }
      if (msg.type === "welcome") {
        // After a reconnect, what happened in between comes from the server's record.
        if (this.welcomed) this.loadHistory().catch((e) => { $("action-error").textContent = errorText(e); });
        this.welcomed = true;
        this.retry = 0;
        this.timeScale = msg.time_scale;
        this.anchor(msg.server_time);
        this.timeline.liveSince ??= msg.server_time;
        this.setLink("live", "live");
      }
      if (!this.historyLoaded && msg.type === "log") this.pending.push(msg);
      else this.onMessage(msg);
    };
    ws.onclose = (event) => {
      if (this.closed || this.ws !== ws) return;
      if (event.code === 1000 || this.state?.phase === "ended") {
        this.setLink("ended", "session ended");
        this.finish();
        return;
      }
      if (event.code === 4401) { auth.onUnauthorized(); return; }
      const delay = Math.min(5000, 500 * 2 ** this.retry++);
      this.setLink("down", `connection lost: reconnecting in ${Math.round(delay / 1000)} s`);
      setTimeout(() => this.connect(), delay);
    };
  }

  onMessage(msg) {
    switch (msg.type) {
      case "welcome": case "state":
        this.renderState(msg.state);
        break;
      case "log":
        this.onLog(msg);
        break;
      case "world":
        this.onWorld(msg);
        break;
      case "session_ended":
        this.setLink("ended", `session ended (${msg.reason})`);
        break;
      default:
        break;
    }
  }

  onLog(msg) {
    this.timeline.live(msg);
    const d = msg.data || {};
    if (msg.kind === "pause" || msg.kind === "resume") this.pausedByRestart = false;
    if (msg.kind === "behaviour") this.segment = segmentFromBehaviour(d);
    else if (msg.kind === "pause" && d.prompt) this.segment = afterPause(this.segment, d.prompt);
    else if (msg.kind === "task_ended" || msg.kind === "session_ended") this.segment = null;
    if (["pause", "prompt_closed", "task_ended", "session_ended"].includes(msg.kind)) this.refreshPrompts();
    this.render();
  }

  onWorld(msg) {
    this.anchor(msg.at);
    this.health = msg.health;
    this.clients = msg.clients;
    const kindOf = Object.fromEntries(msg.health.map((s) => [s.stream, s.kind]));
    const byKind = {};
    for (const [name, data] of Object.entries(msg.streams)) {
      const kind = kindOf[name] ?? name;
      if (!(kind in byKind)) byKind[kind] = data; // the first stream of each kind is shown
    }
    this.view.setWorld(byKind);
    this.prediction.update(msg.predictions);
    if (msg.map_version !== this.mapVersion) this.loadMap(msg.map_version);
    this.queueDraw();
    this.renderHealth();
  }

  async loadMap(version) {
    if (this.mapLoading) return;
    this.mapLoading = true;
    try {
      const map = await api("GET", `/api/sessions/${this.id}/map`);
      this.view.setMap(map.occupancy);
      this.mapVersion = map.version;
      $("view-status").textContent = map.occupancy
        ? `Map ${map.occupancy.width}×${map.occupancy.height} cells at ${map.occupancy.resolution} m (version ${map.version}).`
        : "";
    } catch (error) {
      $("view-status").textContent = `The map could not be loaded: ${errorText(error)}`;
      this.mapVersion = version; // do not retry at 10 Hz; the next version tries again
    } finally {
      this.mapLoading = false;
      this.queueDraw();
    }
  }

  queueDraw() {
    if (this.drawQueued) return;
    this.drawQueued = true;
    requestAnimationFrame(() => {
      this.drawQueued = false;
      if (this.closed) return;
      this.view.draw();
      const t = performance.now();
      if (!(t - (this.describedAt ?? 0) < 2000)) { // a text alternative, not a 10 Hz chatter
        this.describedAt = t;
        $("topdown").setAttribute("aria-label", `Top-down view centred on the robot. ${this.view.describe()}`);
      }
    });
  }

  async finish() {
    // The socket closed because the session ended: show the final record.
    try {
      const session = await api("GET", `/api/sessions/${this.id}`);
      this.session = session;
      if (session.state) this.renderState(session.state); else this.renderEnded(session);
      await this.refreshPrompts();
    } catch (error) {
      $("action-error").textContent = errorText(error);
    }
    this.render();
  }

  // -- state -----------------------------------------------------------------------------------

  activeNow() {
    const s = this.state;
    if (!s) return 0;
    const now = this.now();
    return s.phase === "running" && now !== null ? s.active + Math.max(0, now - s.at) : s.active;
  }

  renderState(state) {
    const before = this.state;
    this.state = state;
    const phase = state.phase;
    const ended = phase === "ended";
    $("s-phase").textContent = ended ? `Ended (${state.ended_reason ?? "?"})`
      : phase === "paused" && this.pausedByRestart ? "Paused: the server restarted"
      : PHASE_LABELS[phase] ?? phase;
    $("s-phase").dataset.phase = phase;
    $("s-task").textContent = state.task_index < 0 ? `not started (${state.task_count} tasks)`
      : `${state.task_index + 1} of ${state.task_count}${state.task_name ? ` · ${state.task_name}` : ""}`;
    const beh = $("s-behaviour");
    beh.textContent = state.behaviour ?? "–";
    beh.style.setProperty("--c", state.behaviour ? behaviourColour(state.behaviour) : "transparent");
    for (const button of document.querySelectorAll("[data-action]")) {
      button.disabled = !ALLOWED[button.dataset.action].includes(phase);
    }
    const announce = [PHASE_LABELS[phase] ?? phase,
      state.task_index >= 0 ? `task ${state.task_index + 1} of ${state.task_count}` : "",
      state.behaviour ? `behaviour ${state.behaviour}` : "",
      state.prompt ? `prompt ${state.prompt.id} open` : ""].filter(Boolean).join(", ");
    if (announce !== this.announced) {
      this.announced = announce;
      $("s-announce").textContent = announce;
    }
    if (before?.prompt?.id !== state.prompt?.id) this.renderPromptBox();
    $("s-answered").textContent = this.answeredText();
    this.render();
  }

  renderEnded(session) {
    this.state = null;
    $("s-phase").textContent = `Ended (${session.ended_reason ?? session.status})`;
    $("s-phase").dataset.phase = "ended";
    for (const button of document.querySelectorAll("[data-action]")) button.disabled = true;
    this.setLink("ended", "session ended");
  }

  answeredText() {
    const counts = {};
    for (const p of this.prompts) counts[p.outcome ?? "open"] = (counts[p.outcome ?? "open"] ?? 0) + 1;
    const parts = ["answered", "skipped", "timed_out", "missed"].filter((k) => counts[k])
      .map((k) => `${counts[k]} ${k.replace("_", " ")}`);
    return parts.length ? `Prompts so far: ${parts.join(", ")}.` : "No prompt closed yet.";
  }

  renderPromptBox() {
    const box = $("s-prompt");
    const prompt = this.state?.prompt;
    box.dataset.open = prompt ? "true" : "false";
    if (prompt) {
      const record = this.prompts.find((p) => p.prompt_id === prompt.id);
      const sw = record ? ` ${record.from_behaviour} → ${record.to_behaviour}` : "";
      $("s-prompt-line").textContent = `${prompt.id}: ${prompt.phase} the switch${sw} (task ${prompt.task_index + 1})`;
      const answers = new Map((record?.answers ?? []).map((a) => [a.question_id, a.rating]));
      $("s-prompt-questions").replaceChildren(...prompt.questions.map((q) => h("li",
        { class: answers.has(q.id) ? "in" : "waiting" },
        h("span", { class: "q" }, q.id), " ",
        answers.has(q.id) ? h("strong", {}, `answered ${answers.get(q.id)}`) : h("span", {}, "waiting"))));
    } else {
      const last = [...this.prompts].reverse().find((p) => p.outcome);
      $("s-prompt-line").textContent = last
        ? `None open. Last: ${last.prompt_id} ${last.outcome}${last.answers.length ? ": "
          + last.answers.map((a) => `${a.question_id} ${a.rating}`).join(", ") : ""}`
        : "None open.";
      $("s-prompt-questions").replaceChildren();
    }
    $("s-answered").textContent = this.answeredText();
  }

  tick() {
    if (this.state) this.render();
  }

  render() {
    const s = this.state;
    if (s) {
      const active = this.activeNow();
      $("s-active").textContent = clockText(active);
      this.renderCountdown(active);
      if (s.prompt) {
        const now = this.now();
        const open = now !== null ? Math.max(0, now - s.prompt.opened_at) : 0;
        $("s-prompt-line").dataset.age = seconds(open, 0);
        $("s-prompt-line").title = `open for ${seconds(open, 0)}`;
      }
    }
    this.timeline.render(this.now() ?? this.timeline.end);
  }

  renderCountdown(active) {
    const s = this.state;
    const out = $("s-next");
    const detail = $("s-next-detail");
    for (const key of ["task", "taskStart", "segmentStart", "behaviour"]) delete out.dataset[key];
    if (!this.schedule) { out.textContent = "–"; return; }
    if (s.phase === "idle") { out.textContent = "–"; detail.textContent = "Starts with the session."; return; }
    if (s.phase === "ended") { out.textContent = "–"; detail.textContent = ""; return; }
    if (s.phase === "between_tasks") { out.textContent = "–"; detail.textContent = "Between tasks: press Next task to go on."; return; }
    if (s.phase === "prompting") {
      out.textContent = "now";
      detail.textContent = `Prompt ${s.prompt?.id ?? ""} is open; active time is frozen until it is answered or skipped.`;
      return;
    }
    if (!this.segment || this.segment.taskIndex !== s.task_index) {
      out.textContent = "?";
      detail.textContent = "Not known yet: this console opened mid-task; known from the next switch or prompt.";
      return;
    }
    // What the countdown is computed from, for anyone checking it (and the tests).
    Object.assign(out.dataset, { task: this.segment.taskIndex, taskStart: this.segment.taskStartActive,
      segmentStart: this.segment.segmentStart, behaviour: this.segment.behaviour });
    const taskNow = active - this.segment.taskStartActive;
    const next = nextPause(this.schedule, this.segment, taskNow);
    if (!next) { out.textContent = "none"; detail.textContent = "No further pause in this task."; return; }
    const left = Math.max(0, next.at - taskNow);
    const real = this.timeScale !== 1 ? ` (${(left / S / this.timeScale).toFixed(1)} s real at ×${this.timeScale})` : "";
    out.textContent = left >= 10 * S ? seconds(left, 0) : seconds(left, 1);
    const what = next.kind === "limit" ? "The task's time limit comes first: the task ends then"
      : next.kind === "before" ? `Before the switch out of ${this.segment.behaviour}`
      : next.nextSegment ? `After the next switch (out of ${this.segment.behaviour})`
      : `After the switch into ${this.segment.behaviour}`;
    detail.textContent = `${what}. Counted in active time${s.phase === "paused" ? ", frozen while paused" : ""}${real}.`;
  }

  renderHealth() {
    const mode = this.session?.mode;
    const phase = this.state?.phase;
    const k = this.timeScale;
    // The server measures in its own clock; with a sped-up clock (demos, tests) waits are shown
    // in real time, which is what "silent for more than 1 s" means to the person watching.
    const realMs = (sessionMs) => (sessionMs === null || sessionMs === undefined ? null : sessionMs / k);
    const expected = mode === "real" ? ["world", "phone"] : ["world"];
    const rows = [];
    for (const role of expected) {
      const c = this.clients.find((x) => x.role === role);
      const label = role === "world" ? (mode === "vr" ? "World (VR)" : "World (robot)") : "Phone";
      if (!c) {
        rows.push(h("tr", { class: "bad", dataset: { role } }, h("th", { scope: "row" }, label),
          h("td", {}, h("span", { class: "badge bad" }, "not connected")), h("td"), h("td"), h("td")));
        continue;
      }
      rows.push(h("tr", { class: c.clock_synced ? "ok" : "warn", dataset: { role } },
        h("th", { scope: "row" }, label, h("div", { class: "hint" }, c.client || "")),
        h("td", {}, h("span", { class: `badge ${c.clock_synced ? "ok" : "warn"}` },
          c.clock_synced ? "connected" : "connected, clock not synced yet")),
        h("td", { class: "num" }, c.clock_synced ? ms(c.offset_ms, 2) : "–"),
        h("td", { class: "num" }, ms(realMs(c.rtt_ms), 2)),
        h("td", { class: "num" }, c.clock_synced ? `${c.drift_ppm.toFixed(1)} ppm` : "–")));
    }
    const consoles = this.clients.filter((c) => c.role === "console").length;
    if (consoles) {
      rows.push(h("tr", { dataset: { role: "console" } }, h("th", { scope: "row" }, "Consoles"),
        h("td", {}, `${consoles} open`), h("td"), h("td"), h("td")));
    }
    $("client-list").replaceChildren(...rows);
    $("health-note").hidden = k === 1;
    $("health-note").textContent = k === 1 ? "" : `The server clock runs ×${k}: ages, latencies and `
      + "round trips are shown in real time, clock offsets and rates in the session's clock.";

    const nowMs = performance.now();
    // In VR the world freezes during every pause; before the start and after the end nothing moves.
    const frozenWorld = phase !== "running" && (mode === "vr" || phase === "idle" || phase === "ended");
    $("streams-empty").hidden = this.health.length > 0;
    $("stream-list").replaceChildren(...this.health.map((st) => {
      // Gaps already there in the first snapshot this console saw are history; any later are news.
      const [gapsBefore, grewAt] = this.gapSeen.get(st.stream) ?? [this.healthSeen ? 0 : st.gaps, -Infinity];
      const grew = st.gaps > gapsBefore ? nowMs : grewAt;
      this.gapSeen.set(st.stream, [st.gaps, grew]);
      const age = realMs(st.last_age_ms);
      const onChange = ON_CHANGE_KINDS.has(st.kind);
      const flags = [];
      let level = "ok";
      if (age === null || (!onChange && age > 1000)) {
        if (frozenWorld) {
          flags.push("silent: the world is paused");
          level = "note";
        } else {
          flags.push(`silent ${age === null ? "(nothing yet)" : `for ${(age / 1000).toFixed(1)} s`}`);
          level = "bad";
        }
      }
      if (st.gaps > 0) {
        const recent = nowMs - grew < 10_000; // a gap is news for 10 s, then history
        flags.push(`${st.gaps} gap${st.gaps > 1 ? "s" : ""}, ${st.missing} missing${recent ? " (new)" : ""}`);
        if (recent) level = "bad"; else if (level !== "bad") level = "warn";
      }
      if (!flags.length) flags.push(onChange ? "ok (on change)" : "ok");
      const name = st.kind === st.stream ? st.stream : `${st.stream} (${st.kind})`;
      const latency = realMs(st.latency_ms_p99);
      return h("tr", { class: level, dataset: { stream: st.stream, level } },
        h("th", { scope: "row" }, name, st.client !== "world" ? ` (${st.client})` : "",
          h("div", {}, h("span", { class: `badge ${level}` }, flags.join("; ")))),
        h("td", { class: "num" }, onChange ? `${st.count} sent` : `${st.rate_hz.toFixed(1)} Hz`),
        h("td", { class: "num" }, age === null ? "never" : `${(age / 1000).toFixed(1)} s`),
        h("td", { class: "num" }, String(st.gaps)),
        h("td", { class: "num" }, latency === null ? "–" : ms(latency, latency >= 100 ? 0 : 1)));
    }));
    this.healthSeen = true;
    this.renderSummary(expected, frozenWorld);
  }

  // At a glance, at the top of the page: who is missing, which streams are in trouble.
  renderSummary(expected, frozenWorld) {
    const badges = [];
    for (const role of expected) {
      const c = this.clients.find((x) => x.role === role);
      badges.push(h("span", { class: `badge ${c ? "ok" : "bad"}` },
        `${role === "world" ? "world" : "phone"} ${c ? "connected" : "not connected"}`));
    }
    const rows = [...$("stream-list").rows];
    const bad = rows.filter((r) => r.dataset.level === "bad").length;
    const warn = rows.filter((r) => r.dataset.level === "warn").length;
    if (!rows.length) badges.push(h("span", { class: "badge note" }, "no streams yet"));
    else if (bad) badges.push(h("span", { class: "badge bad" }, `${bad} of ${rows.length} streams need attention`));
    else if (warn) badges.push(h("span", { class: "badge warn" }, `${rows.length} streams, ${warn} with old gaps`));
    else badges.push(h("span", { class: "badge ok" },
      frozenWorld ? `${rows.length} streams (world paused)` : `all ${rows.length} streams ok`));
    $("s-health").replaceChildren(h("a", { href: "#health-title", onclick: (e) => {
      e.preventDefault(); // the hash routes pages: move focus instead
      $("health-title").scrollIntoView({ block: "start" });
      $("health-title").focus();
    } }, "Clients and streams"), ...badges);
  }

  // -- join link ---------------------------------------------------------------------------------

  async loadJoin() {
    try {
      const creds = await api("GET", `/api/sessions/${this.id}/credentials`);
      const svg = await api("GET", `/api/sessions/${this.id}/join.svg`, undefined, { blob: true });
      if (this.closed) return;
      const url = URL.createObjectURL(svg);
      this.urls.push(url);
      for (const id of ["qr", "print-qr", "qr-big"]) $(id).src = url;
      $("qr").hidden = false;
      $("join-status").textContent = "";
      $("join-url").href = creds.join_url;
      // The token is the participant's credential: shown shortened, copied and printed in full.
      $("join-url").textContent = creds.join_url.replace(/#t=(.{6}).*$/, "#t=$1…");
      $("print-url").textContent = creds.join_url;
      this.joinUrl = creds.join_url;
      this.deviceToken = creds.world_token;
    } catch (error) {
      $("join-status").textContent = error instanceof ApiError && error.detail === "session_ended"
        ? "The session has ended: its join link no longer opens anything."
        : `The join link could not be loaded: ${errorText(error)}`;
    }
  }
}

// Session page controls (the page object changes; the buttons stay).
for (const button of document.querySelectorAll("[data-action]")) {
  button.addEventListener("click", async () => {
    const p = page;
    if (!p) return;
    const { action, confirm: question, confirmLabel } = button.dataset;
    if (question && !(await confirmAction(question, confirmLabel))) return;
    $("action-error").textContent = "";
    try {
      const session = await api("POST", `/api/sessions/${p.id}/${action}`);
      if (p !== page) return;
      if (session.state) p.renderState(session.state);
    } catch (error) {
      $("action-error").textContent = `${button.textContent}: ${errorText(error)}`;
    }
  });
}

$("note-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const p = page;
  const input = $("note-text");
  const text = input.value.trim();
  if (!p || !text) return;
  $("note-error").textContent = "";
  try {
    const note = await api("POST", `/api/sessions/${p.id}/notes`, { text });
    input.value = "";
    p.timeline.note(note.at_ns, "note", note.text); // the live log brings the same note: one entry
    p.render();
  } catch (error) {
    $("note-error").textContent = `The note was not saved: ${errorText(error)}`;
  }
});

$("view-span").addEventListener("change", () => {
  if (page) { page.view.span = Number($("view-span").value); page.queueDraw(); }
});
$("view-heading").addEventListener("change", () => {
  if (page) { page.view.headingUp = $("view-heading").checked; page.queueDraw(); }
});
window.addEventListener("resize", () => page?.queueDraw());

$("join-copy").addEventListener("click", async () => {
  if (!page?.joinUrl) return;
  try {
    await navigator.clipboard.writeText(page.joinUrl);
    $("join-status").textContent = "Link copied.";
  } catch {
    // Without a secure context there is no clipboard API: select the full link for copying.
    const link = $("join-url");
    link.textContent = page.joinUrl;
    getSelection().selectAllChildren(link);
    $("join-status").textContent = "The link is selected: copy it with Ctrl+C.";
  }
});
$("join-print").addEventListener("click", () => window.print());
$("qr-large").addEventListener("click", () => { if ($("qr").src) $("qr-dialog").showModal(); });

// ------------------------------------------------------------------------------ routing

async function route() {
  stopListPolling();
  const hash = location.hash || "#sessions";
  const match = /^#session\/(.+)$/.exec(hash);
  if (page && (!match || decodeURIComponent(match[1]) !== page.id)) { page.close(); page = null; }
  if (!auth.token) {
    show("login");
    $("login-token").focus();
    return;
  }
  try {
    if (match) {
      show("session");
      const id = decodeURIComponent(match[1]);
      if (!page) {
        page = new SessionPage(id);
        await page.open();
      }
    } else if (hash === "#studies") {
      show("studies");
      await loadStudies();
    } else {
      show("sessions");
      startListPolling();
    }
  } catch (error) {
    const target = match ? "action-error" : hash === "#studies" ? "study-result" : "create-error";
    $(target).textContent = errorText(error);
  }
}

async function loadHealth() {
  try {
    const info = await api("GET", "/api/health", undefined, { token: "" });
    serverInfo.timeScale = info.time_scale;
    $("server-info").textContent = info.time_scale !== 1 ? `server clock ×${info.time_scale} (demo or test)` : "";
  } catch {
    $("server-info").textContent = "server unreachable";
  }
}

window.addEventListener("hashchange", route);
loadHealth();
route();

$("export-all").addEventListener("click", () => runExport(null, {
  button: $("export-all"), progress: $("export-progress"), status: $("export-status"),
  link: $("export-download"),
}));
$("s-export").addEventListener("click", () => page && runExport([page.id], {
  button: $("s-export"), progress: $("s-export-progress"), status: $("s-export-status"),
  link: $("s-export-download"),
}));
$("device-copy").addEventListener("click", async () => {
  if (!page || !page.deviceToken) return;
  try {
    await navigator.clipboard.writeText(page.deviceToken);
    $("device-status").textContent = "Copied.";
  } catch {
    // No clipboard (plain http on another host): show it to copy by hand.
    $("device-status").textContent = page.deviceToken;
  }
});
