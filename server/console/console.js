// The experimenter console: studies, sessions, and one live session page. REST for reading and
// acting (docs/server.md); a websocket in the "console" role for live state, the timeline and the
// 10 Hz world snapshot (docs/wire-protocol.md). Plain ES modules, no build step, no third-party code.

import { api, ApiError, auth } from "./api.js";
import { issueLine, scanToml } from "./study-lines.js";
import { Timeline, behaviourColour, clockText } from "./timeline.js";
import { TopDownView } from "./topdown.js";
import { runExport } from "./export.js";
import { RobotCard } from "./robot.js";
import { PredictionStrip } from "./prediction.js";

const $ = (id) => document.getElementById(id);
const S = 1e9;
const VIEWS = ["login", "sessions", "studies", "session", "missing"];
const ON_CHANGE_KINDS = new Set(["occupancy", "goal"]); // sent once per task or on change
const PHASE_LABELS = {
  idle: "Not started", running: "Running", prompting: "Prompt open: paused",
  paused: "Paused by the experimenter", between_tasks: "Between tasks", ended: "Ended",
};
// Which controls the engine takes now comes from the server (`state.controls`); here only why the
// others are off, by phase, in words (shown under the controls and as a tooltip).
const WHY_DISABLED = {
  start: { default: "the session has already started" },
  pause: {
    idle: "the session has not started",
    prompting: "a prompt is open: the session is already paused for it",
    paused: "already paused",
    between_tasks: "between tasks nothing runs",
  },
  resume: { default: "only a pause by the experimenter is resumed here" },
  skip: { default: "no prompt is open" },
  "next-task": { idle: "the session has not started" },
  end: {}, abort: {},
};
const ROLE_NAMES = { world: "world", phone: "phone", robot: "robot" };
// A client the server has not heard from for this long (real time) is flagged as quiet.
const QUIET_MS = 3000;
const LOOPBACK_HOSTS = new Set(["localhost", "127.0.0.1", "[::1]", "::1", "0.0.0.0"]);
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

function sizeText(bytes) {
  if (bytes < 1024) return `${bytes} B`;
  if (bytes < 1024 ** 2) return `${(bytes / 1024).toFixed(1)} kB`;
  if (bytes < 1024 ** 3) return `${(bytes / 1024 ** 2).toFixed(1)} MB`;
  return `${(bytes / 1024 ** 3).toFixed(2)} GB`;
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
    const current = a.dataset.nav === view
      || ((view === "session" || view === "missing") && a.dataset.nav === "sessions");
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

// A code that exists already: "same" (a second session of that person) or "typo".
function askAboutCode(code, participant) {
  const dialog = $("code-dialog");
  const n = participant.sessions.length;
  $("code-text").textContent = `${code} already exists. Is this the same person?`;
  $("code-detail").textContent = `${code} has ${n} session${n === 1 ? "" : "s"} (`
    + `${participant.sessions.slice(-3).join(", ")}${n > 3 ? ", …" : ""}), first seen `
    + `${new Date(participant.created_at).toLocaleString()}. The same person gets a new session `
    + "under the same participant, so the export keeps their sessions together.";
  $("code-same").textContent = `Same person: new session for ${code}`;
  return new Promise((resolve) => {
    dialog.returnValue = "typo";
    dialog.addEventListener("close", () => resolve(dialog.returnValue || "typo"), { once: true });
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
    if (code) {
      const known = await api("GET", `/api/participants?code=${encodeURIComponent(code)}`);
      if (known.length) {
        const latest = known.at(-1);
        if (await askAboutCode(code, latest) !== "same") {
          $("create-error").textContent = `${code} is taken: type the participant's own code.`;
          $("create-code").focus();
          $("create-code").select();
          return;
        }
        delete body.participant_code;
        body.participant_id = latest.id;
      }
    }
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
    this.state = null;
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
    this.stale = false; // the live connection is lost: what is shown is as of `staleSince`
    this.joinOpen = null; // the experimenter's choice to show or hide the join card, if any
    this.robot = new RobotCard();
    this.ticker = setInterval(() => this.tick(), 250);
  }

  now() {
    if (this.stale) return this.staleNow;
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
    $("view-session").dataset.ended = String(session.status === "ended");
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
    $("join-warning").hidden = true;
    $("join-card").dataset.state = "loading";
    $("s-summary").hidden = true;
    $("robot-card").hidden = false;
    this.robot.update(null, false);
    this.robot.render(null);
    $("s-stale").hidden = true;
    $("state-card").dataset.stale = "false";
    $("s-prompt-flag").hidden = true;
    $("controls-why").textContent = "";
    for (const id of ["s-export-warnings", "sum-export-warnings"]) $(id).hidden = true;
    delete $("view-session").dataset.ended;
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
    this.timeline.loadHistory(events, prompts, { behaviour: this.state?.behaviour ?? null,
      taskIndex: this.state?.task_index ?? null });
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
    this.renderSummary();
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
        this.markLive();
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
      this.markStale();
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
    if (["pause", "prompt_closed", "task_ended", "session_ended"].includes(msg.kind)) this.refreshPrompts();
    this.render();
  }

  onWorld(msg) {
    this.anchor(msg.at);
    this.health = msg.health;
    this.clients = msg.clients;
    this.robot.update(msg.robot, msg.clients.some((c) => c.role === "robot"));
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
    this.renderControls(state);
    if (ended) this.showSummary();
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
    this.renderControls(null);
    this.setLink("ended", "session ended");
    this.showSummary();
  }

  // Which controls the engine accepts now, and why the others are off.
  renderControls(state) {
    const phase = state?.phase ?? "ended";
    const allowed = (action) => (state?.controls ?? []).includes(action);
    const why = [];
    for (const button of document.querySelectorAll("[data-action]")) {
      const action = button.dataset.action;
      const on = phase !== "ended" && !this.stale && allowed(action);
      button.disabled = !on;
      const reasons = WHY_DISABLED[action];
      const reason = on ? "" : phase === "ended" ? "the session has ended"
        : this.stale ? "no connection to the server" : reasons[phase] ?? reasons.default ?? "";
      button.title = reason ? `${button.textContent}: ${reason}` : "";
      if (reason && phase !== "ended" && !this.stale) why.push(`${button.textContent}: ${reason}.`);
    }
    $("controls-why").textContent = phase === "ended" ? "The session has ended: no control applies."
      : this.stale ? "Controls are off until the connection to the server is back."
      : why.join(" ");
  }

  markStale() {
    if (this.stale || !this.state || this.state.phase === "ended") return;
    this.staleNow = this.now(); // the clocks stop here: nothing newer is known
    this.stale = true;
    const at = new Date().toLocaleTimeString();
    $("s-stale").textContent = `No connection to the server since ${at}: the state below is from `
      + "then and may be out of date. Reconnecting…";
    $("s-stale").hidden = false;
    $("state-card").dataset.stale = "true";
    $("s-health").replaceChildren(h("span", { class: "badge bad" }, `stale since ${at}`),
      " clients and streams are not updated while the console is disconnected");
    this.renderControls(this.state);
    this.render();
  }

  markLive() {
    if (!this.stale) return;
    this.stale = false;
    $("s-stale").hidden = true;
    $("state-card").dataset.stale = "false";
    if (this.state) this.renderControls(this.state);
  }

  // An ended session: what it gave, the export at hand, nothing live.
  async showSummary() {
    $("view-session").dataset.ended = "true";
    $("s-summary").hidden = false;
    $("s-prompt-flag").hidden = true;
    $("robot-card").hidden = true; // nothing live after the end
    $("s-health").replaceChildren("Session ended: no live clients or streams.");
    $("join-card").dataset.state = "expired";
    $("qr").hidden = true;
    $("qr-large").hidden = true;
    $("join-toggle").hidden = true;
    $("join-joined").hidden = true;
    $("join-body").hidden = false;
    $("join-url").removeAttribute("href");
    $("join-status").textContent = "Expired: the session has ended, its join link opens nothing.";
    this.renderSummary();
    if (!this.session?.ended_at && !this.summaryLoading) await this.reloadEnded();
  }

  async reloadEnded() {
    this.summaryLoading = true;
    try {
      this.session = await api("GET", `/api/sessions/${this.id}`);
      if (!this.closed) this.renderSummary();
    } catch (error) {
      $("action-error").textContent = errorText(error);
    } finally {
      this.summaryLoading = false;
    }
  }

  renderSummary() {
    const s = this.session;
    if (!s || $("s-summary").hidden) return;
    const reason = this.state?.ended_reason ?? s.ended_reason ?? s.status;
    const outcomes = { completed: "Completed: every task done",
      experimenter: "Ended by the experimenter", aborted: "Aborted" };
    $("sum-outcome").textContent = outcomes[reason] ?? `Ended (${reason})`;
    const counts = {};
    for (const p of this.prompts) counts[p.outcome] = (counts[p.outcome] ?? 0) + 1;
    $("sum-prompts").replaceChildren(...["answered", "skipped", "missed", "timed_out"].map((k) =>
      h("span", { class: `badge outcome-${k}`, dataset: { outcome: k } },
        `${counts[k] ?? 0} ${k.replace("_", " ")}`)));
    const started = s.started_at ? new Date(s.started_at) : null;
    const endedAt = s.ended_at ? new Date(s.ended_at) : null;
    const scale = this.timeScale !== 1 ? ` at ×${this.timeScale}` : "";
    const active = this.state ? ` · ${clockText(this.state.active)} active${scale}` : "";
    $("sum-duration").textContent = started && endedAt
      ? `${clockText((endedAt - started) * 1e6)} (${started.toLocaleTimeString()} to `
        + `${endedAt.toLocaleTimeString()})${active}`
      : started ? "–" : "never started";
    const size = s.recording_bytes != null ? ` · ${sizeText(s.recording_bytes)}` : "";
    $("sum-recording").textContent = s.recording ? `${s.recording.split("/").at(-1)}${size}` : "none";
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
    this.renderPromptFlag();
  }

  // The client that answers the open prompt (the phone in real mode, the headset's world in VR):
  // flagged in the prompt box when it is not connected or has gone quiet.
  renderPromptFlag() {
    const flag = $("s-prompt-flag");
    const prompt = this.state?.prompt;
    if (!prompt || this.stale || !this.session) { flag.hidden = true; return; }
    const role = this.session.mode === "real" ? "phone" : "world";
    const name = role === "phone" ? "The phone" : "The headset (world)";
    const c = this.clients.find((x) => x.role === role);
    const quiet = c ? this.quietMs(c) : null;
    let text = "";
    if (!this.healthSeen) text = "";
    else if (!c) text = `${name} is not connected: this prompt waits for it.`;
    else if (quiet !== null) {
      text = `${name} has not been heard from for ${(quiet / 1000).toFixed(1)} s: it may have left `
        + "the network.";
    }
    flag.hidden = !text;
    if (flag.textContent !== text) flag.textContent = text;
  }

  // Milliseconds since the server last heard from a client (real time, whatever the server
  // clock's speed), when over QUIET_MS; else null.
  quietMs(c) {
    if (c.last_heard_ms === undefined || c.last_heard_ms === null) return null;
    return c.last_heard_ms > QUIET_MS ? c.last_heard_ms : null;
  }

  tick() {
    if (this.state) this.render();
    if (this.state && !this.stale) this.robot.render(this.state.phase); // its age ticks on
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

  // The next scheduled point as the engine computes it (`state.next`), counted down here only.
  renderCountdown(active) {
    const s = this.state;
    const out = $("s-next");
    const detail = $("s-next-detail");
    // While the experimenter pauses, the engine schedules nothing: the point seen last while
    // running is still where the session will pick up (active time stands still meanwhile).
    if (s.phase === "running") this.lastNext = s.next ?? null;
    const next = s.next ?? (s.phase === "paused" && this.lastNext?.task_index === s.task_index
      ? this.lastNext : null);
    out.dataset.kind = next?.kind ?? "";
    out.dataset.at = next ? String(next.at_active) : "";
    if (s.phase === "idle") { out.textContent = "–"; detail.textContent = "Starts with the session."; return; }
    if (s.phase === "ended") { out.textContent = "–"; detail.textContent = ""; return; }
    if (s.phase === "between_tasks") { out.textContent = "–"; detail.textContent = "Between tasks: press Next task to go on."; return; }
    const real = (left) => (this.timeScale !== 1
      ? ` (${(left / S / this.timeScale).toFixed(1)} s real at ×${this.timeScale})` : "");
    if (s.phase === "prompting") {
      const open = `Prompt ${s.prompt?.id ?? ""} is open; active time is frozen until it is `
        + "answered or skipped";
      if (next?.kind === "prompt_timeout") {
        const left = Math.max(0, next.due - (this.now() ?? next.due));
        out.textContent = seconds(left, left >= 10 * S ? 0 : 1);
        detail.textContent = `${open}, or it times out then${real(left)}.`;
      } else {
        out.textContent = "now";
        detail.textContent = `${open}.`;
      }
      return;
    }
    if (!next && s.phase === "paused") {
      out.textContent = "–";
      detail.textContent = "Paused: nothing is scheduled until Resume; the countdown comes back "
        + "then.";
      return;
    }
    if (!next) {
      out.textContent = "none";
      detail.textContent = "Nothing more is scheduled in this task.";
      return;
    }
    const left = Math.max(0, next.at_active - active);
    out.textContent = left >= 10 * S ? seconds(left, 0) : seconds(left, 1);
    const what = {
      pause: `A pause for a prompt (${s.behaviour ? `now ${s.behaviour}` : "the robot stops"})`,
      switch: `The behaviour switches (out of ${s.behaviour ?? "the current one"})`,
      task_limit: "The task's time limit comes first: the task ends then",
    }[next.kind] ?? `Next: ${next.kind}`;
    const frozen = s.phase === "paused" ? ", frozen while paused" : "";
    detail.textContent = `${what}. Counted in active time${frozen}${real(left)}.`;
  }

  renderHealth() {
    const mode = this.session?.mode;
    const phase = this.state?.phase;
    const k = this.timeScale;
    // The server measures in its own clock; with a sped-up clock (demos, tests) waits are shown
    // in real time, which is what "silent for more than 1 s" means to the person watching.
    const realMs = (sessionMs) => (sessionMs === null || sessionMs === undefined ? null : sessionMs / k);
    const expected = this.expectedRoles();
    const labels = { world: mode === "vr" ? "World (VR)" : "World (simulator or tracker)",
      robot: "Robot", phone: "Phone" };
    // The robot is optional: its row is there when it is connected, or as a note.
    const shown = ["world", "robot", "phone"].filter((role) => expected.includes(role)
      || role === "robot" || this.clients.some((x) => x.role === role));
    const rows = [];
    for (const role of shown) {
      const c = this.clients.find((x) => x.role === role);
      const label = labels[role];
      if (!c) {
        const needed = expected.includes(role);
        rows.push(h("tr", { class: needed ? "bad" : "", dataset: { role } },
          h("th", { scope: "row" }, label),
          h("td", {}, h("span", { class: `badge ${needed ? "bad" : "note"}` },
            needed ? "not connected" : "not connected (optional)")),
          h("td"), h("td"), h("td"), h("td")));
        continue;
      }
      const quiet = this.quietMs(c);
      const heard = c.last_heard_ms === undefined || c.last_heard_ms === null ? "–"
        : `${(c.last_heard_ms / 1000).toFixed(1)} s ago`;
      const level = quiet !== null ? "bad" : c.clock_synced ? "ok" : "warn";
      rows.push(h("tr", { class: level, dataset: { role } },
        h("th", { scope: "row" }, label, h("div", { class: "hint" }, c.client || "")),
        h("td", {}, h("span", { class: `badge ${level}` }, quiet !== null
          ? `quiet for ${(quiet / 1000).toFixed(1)} s`
          : c.clock_synced ? "connected" : "connected, clock not synced yet")),
        h("td", { class: "num", dataset: { heard: "" } }, heard),
        h("td", { class: "num" }, c.clock_synced ? ms(c.offset_ms, 2) : "–"),
        h("td", { class: "num" }, ms(realMs(c.rtt_ms), 2)),
        h("td", { class: "num" }, c.clock_synced ? `${c.drift_ppm.toFixed(1)} ppm` : "–")));
    }
    const consoles = this.clients.filter((c) => c.role === "console").length;
    if (consoles) {
      rows.push(h("tr", { dataset: { role: "console" } }, h("th", { scope: "row" }, "Consoles"),
        h("td", {}, `${consoles} open`), h("td"), h("td"), h("td"), h("td")));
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
    this.renderHealthSummary(expected, frozenWorld);
    this.renderJoinCard();
    this.renderPromptFlag();
    this.robot.render(phase);
  }

  // Once the participant's side has joined, the join card folds to one line, so the controls stay
  // in view while a prompt is open; the experimenter can open it again.
  renderJoinCard() {
    if ($("join-card").dataset.state === "expired") return;
    const role = this.session?.mode === "real" ? "phone" : "world";
    const joined = this.clients.some((c) => c.role === role);
    if (this.wasJoined && !joined) this.joinOpen = null; // gone: it may have to join again
    this.wasJoined = joined;
    const open = this.joinOpen ?? !joined;
    $("join-body").hidden = !open;
    $("join-card").dataset.collapsed = String(!open);
    $("join-toggle").hidden = !joined && this.joinOpen === null;
    $("join-toggle").textContent = open ? "Hide" : "Show the join link";
    $("join-toggle").setAttribute("aria-expanded", String(open));
    $("join-joined").hidden = !joined;
    const text = role === "phone" ? "The phone has joined." : "The world has joined.";
    if ($("join-joined").textContent !== text) $("join-joined").textContent = text;
  }

  // At a glance, at the top of the page: who is missing, which streams are in trouble.
  renderHealthSummary(expected, frozenWorld) {
    if ($("view-session").dataset.ended === "true" || this.stale) return;
    const badges = [];
    // The clients the session needs, and the robot when it is there (it is optional).
    const listed = this.clients.some((x) => x.role === "robot") ? [...expected, "robot"] : expected;
    for (const role of listed) {
      const c = this.clients.find((x) => x.role === role);
      const quiet = c ? this.quietMs(c) : null;
      badges.push(h("span", { class: `badge ${c && quiet === null ? "ok" : "bad"}` },
        `${ROLE_NAMES[role]} ${!c ? "not connected"
          : quiet !== null ? `quiet for ${(quiet / 1000).toFixed(1)} s` : "connected"}`));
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

  // The clients the session needs: in VR the world (the headset answers); in real mode the
  // phone and a world side, which a connected robot is (docs/robot.md, "Who is who").
  expectedRoles() {
    if (this.session?.mode !== "real") return ["world"];
    return this.clients.some((c) => c.role === "robot") ? ["phone"] : ["world", "phone"];
  }

  // The clients the session needs that are not connected (as of the last snapshot).
  missingClients() {
    return this.expectedRoles().filter((role) => !this.clients.some((c) => c.role === role));
  }

  // -- join link ---------------------------------------------------------------------------------

  async loadJoin() {
    try {
      const creds = await api("GET", `/api/sessions/${this.id}/credentials`);
      const svg = await api("GET", `/api/sessions/${this.id}/join.svg`, undefined, { blob: true });
      if (this.closed || $("join-card").dataset.state === "expired") return;
      const url = URL.createObjectURL(svg);
      this.urls.push(url);
      for (const id of ["qr", "print-qr", "qr-big"]) $(id).src = url;
      $("join-status").textContent = "";
      const host = new URL(creds.join_url).hostname;
      const loopback = LOOPBACK_HOSTS.has(host) || host.startsWith("127.");
      $("join-card").dataset.state = loopback ? "loopback" : "ok";
      $("qr").hidden = loopback;
      $("qr-large").hidden = loopback;
      $("join-warning").hidden = !loopback;
      if (loopback) {
        $("join-warning").replaceChildren(h("strong", {}, "No phone can open this link."),
          ` It points at ${host}, this computer itself. Set `,
          h("code", {}, "SEAN_TOGETHER_PUBLIC_URL"),
          " to the address phones reach on the lab network (for example ",
          h("code", {}, "https://192.168.1.20:8000"),
          ") and restart the server (docs/console.md).");
      }
      $("join-url").href = creds.join_url;
      // The token is the participant's credential: shown shortened, copied and printed in full.
      $("join-url").textContent = creds.join_url.replace(/#t=(.{6}).*$/, "#t=$1…");
      $("print-url").textContent = creds.join_url;
      this.joinUrl = creds.join_url;
      this.deviceToken = creds.world_token;
      this.robotToken = creds.robot_token;
    } catch (error) {
      if (error instanceof ApiError && error.detail === "session_ended") {
        this.showSummary();
      } else {
        $("join-status").textContent = `The join link could not be loaded: ${errorText(error)}`;
      }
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
    if (action === "start") {
      const missing = p.missingClients();
      if (missing.length) {
        const who = missing.map((r) => `the ${ROLE_NAMES[r]}`).join(" and ");
        const are = missing.length > 1 ? "are" : "is";
        const text = `${who[0].toUpperCase()}${who.slice(1)} ${are} not connected: start anyway?`;
        if (!(await confirmAction(text, "Start anyway"))) return;
      }
    }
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
    if (match && error instanceof ApiError && error.status === 404) {
      page?.close();
      page = null;
      $("missing-id").textContent = decodeURIComponent(match[1]);
      show("missing");
      return;
    }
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
  link: $("export-download"), warnings: $("export-warnings"),
}));
for (const prefix of ["s", "sum"]) {
  $(`${prefix}-export`).addEventListener("click", () => {
    if (!page) return;
    const phase = page.state?.phase ?? (page.session?.status === "ended" ? "ended" : "idle");
    const notes = phase !== "ended" ? ["This session has not ended: the export leaves out its "
      + "open part (the recording is not finished, the open task and prompt are missing)."] : [];
    runExport([page.id], {
      button: $(`${prefix}-export`), progress: $(`${prefix}-export-progress`),
      status: $(`${prefix}-export-status`), link: $(`${prefix}-export-download`),
      warnings: $(`${prefix}-export-warnings`),
    }, notes);
  });
}
$("join-toggle").addEventListener("click", () => {
  if (!page) return;
  page.joinOpen = $("join-body").hidden;
  page.renderJoinCard();
});
for (const [button, which, name] of [["device-copy", "deviceToken", "world"],
  ["robot-copy", "robotToken", "robot"]]) {
  $(button).addEventListener("click", async () => {
    const token = page?.[which];
    if (!token) return;
    try {
      await navigator.clipboard.writeText(token);
      $("device-status").textContent = `The ${name} token is copied.`;
    } catch {
      // No clipboard (plain http on another host): show it to copy by hand.
      $("device-status").textContent = `The ${name} token: ${token}`;
    }
  });
}
