// The participant's survey page (role "phone", docs/wire-protocol.md). It joins with the token in
// the URL fragment, says "Follow the robot" while the robot navigates, shows the open prompt's
// questions, and makes sure every submitted answer reaches the server: an answer stays in
// localStorage until the server acknowledges it, across lost Wi-Fi, locked screens and reloads.

const PROTOCOL_VERSION = 1;
const CLIENT_NAME = "mobile-survey/0.1";

const BACKOFF_BASE_MS = 250;
const BACKOFF_CAP_MS = 4000;
const IDLE_PROBE_MS = 5000; // ping when the server has been silent this long...
const PROBE_TIMEOUT_MS = 4000; // ...and give the socket up if nothing comes back in time
const WELCOME_TIMEOUT_MS = 10000; // from creating the socket to the welcome
const THANKS_MIN_MS = 2000; // the confirmation stays up at least this long
const CLOCK_PROBES = 4;
const CLOCK_PROBE_GAP_MS = 300;

const CLOSE_UNSUPPORTED = 4400;
const CLOSE_UNAUTHENTICATED = 4401;
const CLOSE_FORBIDDEN = 4403;
const CLOSE_REPLACED = 4409;

const KEY_PREFIX = "sean-together/";
const answerKey = (sessionId, promptId) => `${KEY_PREFIX}answer/${sessionId}/${promptId}`;
const draftKey = (sessionId, promptId) => `${KEY_PREFIX}draft/${sessionId}/${promptId}`;

// Client clock, integer nanoseconds since the Unix epoch (Date-based, monotonic within the page).
// Past 2^53 a double keeps ~256 ns of precision, far below what a tap needs.
const nowNs = () => Math.round(performance.timeOrigin * 1e6 + performance.now() * 1e6);

// ------------------------------------------------------------------------------------ storage

// localStorage can be missing or throw (private browsing, full quota): fall back to memory, so the
// page still works while it stays open.
const store = (() => {
  const memory = new Map();
  let backing = null;
  try {
    const probe = `${KEY_PREFIX}probe`;
    localStorage.setItem(probe, "1");
    localStorage.removeItem(probe);
    backing = localStorage;
  } catch {
    backing = null;
  }
  return {
    get(key) {
      try {
        const text = backing ? backing.getItem(key) : memory.get(key);
        return text == null ? null : JSON.parse(text);
      } catch {
        return null;
      }
    },
    set(key, value) {
      const text = JSON.stringify(value);
      memory.set(key, text);
      try {
        backing?.setItem(key, text);
      } catch {
        // Quota: the copy in memory still delivers the answer while the page is open.
      }
    },
    remove(key) {
      memory.delete(key);
      try {
        backing?.removeItem(key);
      } catch {}
    },
    keys(prefix) {
      const found = new Set([...memory.keys()].filter((k) => k.startsWith(prefix)));
      try {
        for (let i = 0; backing && i < backing.length; i++) {
          const k = backing.key(i);
          if (k && k.startsWith(prefix)) found.add(k);
        }
      } catch {}
      return [...found];
    },
  };
})();

// ------------------------------------------------------------------------------------- state

const app = {
  token: readToken(),
  ws: null,
  welcomed: false,
  everWelcomed: false,
  attempt: 0, // reconnect attempts since the last welcome
  retryTimer: null,
  socketCreatedAt: 0,
  lastHeard: 0, // performance.now() of the last message from the server
  probeDeadline: 0, // set while a liveness ping is outstanding
  lastTick: 0,
  stopped: null, // "invalid" | "ended" | "replaced" | "outdated": no more reconnecting
  sessionId: null,
  participantId: null,
  state: null, // the latest SessionState
  prompt: null, // the open prompt, if any
  ratings: {}, // the open prompt's choices so far: {question_id: 1..5}
  inflight: [], // prompt ids of answers sent on this socket, awaiting ack or error, in order
  acked: new Set(),
  rejected: new Set(), // stored answers the server refused as invalid: ask again
  thanksUntil: 0,
  vibrated: new Set(),
  pingId: 0,
  pings: new Map(), // ping id -> t0
  clockSamples: [],
  screen: null,
  wakeLock: null,
};

function readToken() {
  const params = new URLSearchParams(location.hash.replace(/^#/, ""));
  const token = params.get("t");
  return token && token.trim() ? token.trim() : null;
}

function outboxKeys() {
  return app.sessionId ? store.keys(`${KEY_PREFIX}answer/${app.sessionId}/`) : [];
}

function hasOutbox(promptId) {
  return app.sessionId != null && store.get(answerKey(app.sessionId, promptId)) != null;
}

// --------------------------------------------------------------------------------- connection

function socketUrl() {
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  return `${scheme}//${location.host}/ws`;
}

function connect() {
  clearTimeout(app.retryTimer);
  app.retryTimer = null;
  if (app.stopped) return;
  discardSocket();
  let ws;
  try {
    ws = new WebSocket(socketUrl());
  } catch {
    scheduleReconnect();
    return;
  }
  app.ws = ws;
  app.welcomed = false;
  app.inflight = [];
  app.pings.clear();
  app.clockSamples = [];
  app.probeDeadline = 0;
  app.socketCreatedAt = performance.now();
  ws.onopen = () => {
    send({ type: "hello", version: PROTOCOL_VERSION, role: "phone", token: app.token, client: CLIENT_NAME });
  };
  ws.onmessage = (event) => {
    if (app.ws !== ws) return;
    app.lastHeard = performance.now();
    app.probeDeadline = 0;
    let msg;
    try {
      msg = JSON.parse(event.data);
    } catch {
      return;
    }
    handle(msg);
    render();
  };
  ws.onclose = (event) => {
    if (app.ws !== ws) return;
    app.ws = null;
    closed(event.code);
  };
  render();
}

// Give up a socket that may be dead without the browser knowing (Wi-Fi gone, phone asleep): a
// close handshake would wait for a peer that is not there, so detach it and start afresh.
function discardSocket() {
  const ws = app.ws;
  if (!ws) return;
  app.ws = null;
  ws.onopen = ws.onmessage = ws.onclose = ws.onerror = null;
  try {
    ws.close();
  } catch {}
}

function dropAndReconnect() {
  discardSocket();
  closed(1006);
}

function closed(code) {
  app.welcomed = false;
  app.inflight = [];
  app.probeDeadline = 0;
  if (code === CLOSE_UNAUTHENTICATED || code === CLOSE_FORBIDDEN) stop("invalid");
  else if (code === CLOSE_UNSUPPORTED) stop("outdated");
  else if (code === CLOSE_REPLACED) stop("replaced");
  else scheduleReconnect();
  render();
}

function stop(reason) {
  if (app.stopped !== "ended") app.stopped = reason;
  clearTimeout(app.retryTimer);
  app.retryTimer = null;
  if (reason === "ended") discardSocket();
}

function backoffMs(attempt) {
  const base = Math.min(BACKOFF_CAP_MS, BACKOFF_BASE_MS * 2 ** attempt);
  return Math.round(base * (0.75 + Math.random() * 0.5)); // jitter: phones do not reconnect in step
}

function scheduleReconnect() {
  if (app.stopped || app.retryTimer) return;
  const delay = backoffMs(app.attempt);
  app.attempt += 1;
  app.retryTimer = setTimeout(() => {
    app.retryTimer = null;
    connect();
  }, delay);
}

// Back from the lock screen, another app or a dead network: reconnect now, or check the socket.
// Only the page the participant is looking at takes a replaced connection back, so two open tabs
// never keep replacing each other.
function resume({ visible = false } = {}) {
  if (app.stopped === "replaced" && visible) app.stopped = null;
  if (app.stopped) return;
  const ws = app.ws;
  if (!ws || ws.readyState === WebSocket.CLOSING || ws.readyState === WebSocket.CLOSED) {
    connect();
  } else if (ws.readyState === WebSocket.OPEN && app.welcomed) {
    probe(); // an OPEN socket may be a dead one; a fresh ping tells
  }
  requestWakeLock();
  render();
}

function send(msg) {
  const ws = app.ws;
  if (!ws || ws.readyState !== WebSocket.OPEN) return false;
  try {
    ws.send(JSON.stringify(msg));
    return true;
  } catch {
    return false;
  }
}

function ping() {
  const id = ++app.pingId;
  const t0 = nowNs();
  if (send({ type: "ping", id, t0 })) app.pings.set(id, t0);
}

function probe() {
  ping();
  app.probeDeadline = performance.now() + PROBE_TIMEOUT_MS;
}

function tick() {
  const now = performance.now();
  const frozen = app.lastTick && now - app.lastTick > 3000; // the page was asleep: timers were late
  app.lastTick = now;
  const ws = app.ws;
  if (!ws || app.stopped) return;
  if (!app.welcomed) {
    if (now - app.socketCreatedAt > WELCOME_TIMEOUT_MS) dropAndReconnect();
    return;
  }
  if (app.probeDeadline && frozen) {
    app.probeDeadline = now + PROBE_TIMEOUT_MS; // the pong may be queued behind this timer
  } else if (app.probeDeadline && now > app.probeDeadline) {
    dropAndReconnect();
  } else if (!app.probeDeadline && now - app.lastHeard > IDLE_PROBE_MS) {
    probe();
  }
}

// ------------------------------------------------------------------------------------ messages

function handle(msg) {
  switch (msg.type) {
    case "welcome":
      welcome(msg);
      break;
    case "state":
      applyState(msg.state);
      break;
    case "prompt":
      openPrompt(msg.prompt);
      break;
    case "prompt_closed":
      closePrompt(msg.prompt_id);
      break;
    case "answer_ack":
      acknowledged(msg.prompt_id);
      break;
    case "session_ended":
      stop("ended");
      break;
    case "error":
      serverError(msg);
      break;
    case "pong":
      pong(msg);
      break;
    default:
      // task_ended is followed by a state; anything else is not for this page.
      break;
  }
}

function welcome(msg) {
  app.welcomed = true;
  app.everWelcomed = true;
  app.attempt = 0;
  app.sessionId = msg.session_id;
  app.participantId = msg.participant_id ?? null;
  applyState(msg.state);
  const keep = app.prompt ? draftKey(app.sessionId, app.prompt.id) : null;
  for (const key of store.keys(`${KEY_PREFIX}draft/${app.sessionId}/`)) {
    if (key !== keep) store.remove(key); // drafts of prompts that closed while the page was away
  }
  flushOutbox();
  for (let i = 0; i < CLOCK_PROBES; i++) {
    const ws = app.ws;
    setTimeout(() => app.ws === ws && app.welcomed && ping(), i * CLOCK_PROBE_GAP_MS);
  }
  requestWakeLock();
}

function applyState(state) {
  if (!state) return;
  app.state = state;
  if (state.phase === "ended") stop("ended");
  if (state.prompt) openPrompt(state.prompt);
  else if (app.prompt) closePrompt(app.prompt.id);
}

function openPrompt(prompt) {
  if (app.prompt && app.prompt.id === prompt.id) return;
  app.prompt = prompt;
  app.ratings = store.get(draftKey(app.sessionId, prompt.id)) ?? {};
  buildForm(prompt);
  const answered = app.acked.has(prompt.id) || hasOutbox(prompt.id);
  if (!answered && !app.vibrated.has(prompt.id)) {
    app.vibrated.add(prompt.id);
    try {
      navigator.vibrate?.([200, 100, 200]);
    } catch {}
  }
}

function closePrompt(promptId) {
  if (!app.prompt || app.prompt.id !== promptId) return;
  store.remove(draftKey(app.sessionId, promptId));
  app.prompt = null;
  app.ratings = {};
}

function acknowledged(promptId) {
  store.remove(answerKey(app.sessionId, promptId)); // duplicate or not: the server has it
  app.inflight = app.inflight.filter((id) => id !== promptId);
  app.acked.add(promptId);
  app.rejected.delete(promptId);
  app.thanksUntil = performance.now() + THANKS_MIN_MS;
  setTimeout(render, THANKS_MIN_MS + 50);
}

function serverError(msg) {
  if (msg.ref !== "answer") {
    console.warn("server error", msg.code, msg.message);
    return;
  }
  // Errors carry no prompt id; the server answers in order, so it is the oldest answer in flight.
  const promptId = app.inflight.shift();
  if (promptId == null) return;
  if (msg.code === "prompt_not_open") {
    store.remove(answerKey(app.sessionId, promptId)); // skipped or closed meanwhile: not needed
  } else if (msg.code === "bad_ratings" || msg.code === "rating_out_of_range" || msg.code === "invalid_message") {
    app.rejected.add(promptId); // kept, but ask again: a new submit replaces it
  }
  console.warn("answer refused", promptId, msg.code, msg.message);
}

function pong(msg) {
  const t3 = nowNs();
  const t0 = app.pings.get(msg.id);
  if (t0 == null) return;
  app.pings.delete(msg.id);
  const rtt = Math.max(0, t3 - t0 - (msg.t2 - msg.t1));
  const offset = (msg.t1 - t0 + (msg.t2 - t3)) / 2; // server = client + offset
  app.clockSamples.push({ rtt, offset, at: (t0 + t3) / 2 });
  if (app.clockSamples.length === CLOCK_PROBES) {
    // The probe with the shortest round trip is the least disturbed by queues on the way.
    const best = app.clockSamples.reduce((a, b) => (b.rtt < a.rtt ? b : a));
    send({
      type: "clock",
      offset: Math.round(best.offset),
      rtt: Math.round(best.rtt),
      drift_ppm: 0,
      at: Math.round(best.at),
    });
  }
}

// ------------------------------------------------------------------------------------- answers

function sendAnswer(record) {
  if (!app.welcomed || app.rejected.has(record.prompt_id)) return;
  const sent = send({
    type: "answer",
    prompt_id: record.prompt_id,
    ratings: record.ratings,
    tapped_at: record.tapped_at,
  });
  if (sent) app.inflight.push(record.prompt_id);
}

function flushOutbox() {
  const records = outboxKeys()
    .map((key) => store.get(key))
    .filter((r) => r && r.session_id === app.sessionId)
    .sort((a, b) => a.saved_at - b.saved_at);
  for (const record of records) sendAnswer(record);
}

function submit() {
  const prompt = app.prompt;
  if (!prompt || !allAnswered(prompt)) return;
  const ratings = {};
  for (const q of prompt.questions) ratings[q.id] = app.ratings[q.id];
  const record = {
    session_id: app.sessionId,
    prompt_id: prompt.id,
    ratings,
    tapped_at: nowNs(),
    saved_at: Date.now(),
  };
  store.set(answerKey(app.sessionId, prompt.id), record); // first on the phone, then on the wire
  store.remove(draftKey(app.sessionId, prompt.id));
  app.rejected.delete(prompt.id);
  sendAnswer(record);
  if (app.welcomed) probe(); // a socket that only looks open should not hold the answer long
  render();
}

function allAnswered(prompt) {
  return prompt.questions.every((q) => Number.isInteger(app.ratings[q.id]));
}

// ------------------------------------------------------------------------------------------ UI

const $ = (id) => document.getElementById(id);

function buildForm(prompt) {
  const form = $("prompt-form");
  form.dataset.promptId = prompt.id;
  const box = $("questions");
  box.replaceChildren();
  prompt.questions.forEach((q, i) => {
    const fieldset = document.createElement("fieldset");
    fieldset.className = "q";
    fieldset.dataset.questionId = q.id;
    const legend = document.createElement("legend");
    legend.className = "q-text";
    const num = document.createElement("span");
    num.className = "q-num";
    num.textContent = `Question ${i + 1} of ${prompt.questions.length}`;
    legend.append(num, document.createTextNode(q.text));
    const choices = document.createElement("div");
    choices.className = "choices";
    q.anchors.forEach((anchor, j) => {
      const rating = j + 1;
      const button = document.createElement("button");
      button.type = "button";
      button.className = "choice";
      button.dataset.rating = String(rating);
      button.setAttribute("aria-pressed", "false");
      const n = document.createElement("span");
      n.className = "choice-n";
      n.textContent = String(rating);
      const label = document.createElement("span");
      label.className = "choice-label";
      label.textContent = anchor;
      button.append(n, label);
      button.addEventListener("click", () => choose(q.id, rating));
      choices.append(button);
    });
    choices.addEventListener("keydown", moveFocus);
    fieldset.append(legend, choices);
    box.append(fieldset);
  });
}

function choose(questionId, rating) {
  const prompt = app.prompt;
  if (!prompt) return;
  const first = app.ratings[questionId] == null;
  app.ratings = { ...app.ratings, [questionId]: rating };
  store.set(draftKey(app.sessionId, prompt.id), app.ratings); // survives a reload mid-answer
  render();
  if (first) {
    // Bring the next question up; after the last one, scroll to the end of the form, where the
    // sticky Submit bar rests below the last question instead of covering it.
    const next = prompt.questions.find((q) => app.ratings[q.id] == null);
    const behavior = matchMedia("(prefers-reduced-motion: reduce)").matches ? "auto" : "smooth";
    if (next) {
      document.querySelector(`fieldset[data-question-id="${CSS.escape(next.id)}"]`)
        ?.scrollIntoView({ behavior, block: "start" });
    } else {
      window.scrollTo({ top: document.documentElement.scrollHeight, behavior });
    }
  }
}

// Up/down (and left/right) move between the five choices of a question.
function moveFocus(event) {
  const step = { ArrowDown: 1, ArrowRight: 1, ArrowUp: -1, ArrowLeft: -1 }[event.key];
  if (!step) return;
  const buttons = [...event.currentTarget.querySelectorAll("button")];
  const i = buttons.indexOf(document.activeElement);
  if (i < 0) return;
  event.preventDefault();
  buttons[Math.max(0, Math.min(buttons.length - 1, i + step))].focus();
}

// The server sends prompt_closed and the new state before the answer_ack, so "Sending…" rests on
// the stored answer, not on the prompt still being open.
function currentScreen() {
  if (app.stopped) return app.stopped;
  if (performance.now() < app.thanksUntil) return "thanks";
  const prompt = app.prompt;
  const unanswered = (id) => !app.acked.has(id) && (!hasOutbox(id) || app.rejected.has(id));
  if (prompt && unanswered(prompt.id)) return "prompt";
  const unsent = outboxKeys().some((key) => !app.rejected.has(store.get(key)?.prompt_id));
  if (unsent) return app.welcomed ? "sending" : "kept";
  if (prompt) return "thanks"; // acknowledged, the prompt not yet closed
  return app.state ? "follow" : "connecting";
}

const WAITING = {
  idle: ["Please wait", "The study will start soon. Keep this page open."],
  paused: ["Please wait", "The robot has stopped. The experimenter will continue soon."],
  prompting: ["Please wait", "Keep this page open."],
  between_tasks: ["Please wait", "The next task will start soon."],
};

function renderFollow() {
  const state = app.state;
  const [title, text] = WAITING[state?.phase] ?? ["Follow the robot", "When the robot stops, questions will appear here."];
  $("follow-title").textContent = title;
  $("follow-text").textContent = text;
  $("screen-follow").dataset.phase = state?.phase ?? "";
  const showTask = state && state.task_count > 0 && state.phase !== "idle";
  $("task-progress").textContent = showTask
    ? `Task ${Math.min(state.task_index + 1, state.task_count)} of ${state.task_count}`
    : "";
}

function renderPrompt() {
  const prompt = app.prompt;
  if (!prompt) return;
  for (const fieldset of document.querySelectorAll("#questions fieldset")) {
    const chosen = app.ratings[fieldset.dataset.questionId];
    fieldset.classList.toggle("answered", chosen != null);
    for (const button of fieldset.querySelectorAll("button.choice")) {
      button.setAttribute("aria-pressed", String(Number(button.dataset.rating) === chosen));
    }
  }
  const total = prompt.questions.length;
  const done = prompt.questions.filter((q) => app.ratings[q.id] != null).length;
  $("submit").disabled = done < total;
  $("submit-hint").textContent = done < total ? `${done} of ${total} answered` : "All answered";
}

function renderConnection() {
  let kind;
  let text;
  if (app.stopped === "ended") [kind, text] = ["off", "Session ended"];
  else if (app.stopped) [kind, text] = ["off", "Not connected"];
  else if (app.welcomed) [kind, text] = ["ok", "Connected"];
  else if (!app.everWelcomed && app.attempt === 0) [kind, text] = ["connecting", "Connecting…"];
  else if (navigator.onLine === false) [kind, text] = ["down", "Offline — reconnecting…"];
  else [kind, text] = ["down", "Reconnecting…"];
  const conn = $("conn");
  if (conn.dataset.conn !== kind) conn.dataset.conn = kind;
  if ($("conn-text").textContent !== text) $("conn-text").textContent = text;
}

function render() {
  renderConnection();
  const screen = currentScreen();
  if (screen === "follow") renderFollow();
  if (screen === "prompt") renderPrompt();
  $("participant").textContent = app.participantId ? `Participant ${app.participantId}` : "";
  document.body.dataset.screen = screen;
  if (screen === app.screen) return;
  app.screen = screen;
  for (const section of document.querySelectorAll("section.screen")) {
    section.hidden = section.dataset.screen !== screen;
  }
  window.scrollTo(0, 0);
  document.querySelector(`section[data-screen="${screen}"] h1`)?.focus({ preventScroll: true });
}

// Keep the screen on while the study runs, where the browser allows it.
async function requestWakeLock() {
  if (!("wakeLock" in navigator) || document.visibilityState !== "visible" || app.stopped) return;
  if (app.wakeLock && !app.wakeLock.released) return;
  try {
    app.wakeLock = await navigator.wakeLock.request("screen");
  } catch {
    app.wakeLock = null;
  }
}

// ------------------------------------------------------------------------------------- startup

function start() {
  $("prompt-form").addEventListener("submit", (event) => {
    event.preventDefault();
    submit();
  });
  $("use-here").addEventListener("click", () => {
    app.stopped = null;
    app.attempt = 0;
    connect();
  });
  $("reload").addEventListener("click", () => location.reload());
  document.addEventListener("visibilitychange", () => {
    if (document.visibilityState === "visible") resume({ visible: true });
  });
  window.addEventListener("pageshow", (event) => event.persisted && resume({ visible: true }));
  window.addEventListener("online", () => resume());
  window.addEventListener("offline", () => {
    if (app.welcomed) probe(); // the socket may or may not have survived; the probe finds out
    render();
  });
  window.addEventListener("hashchange", () => location.reload()); // another join link
  setInterval(tick, 1000);

  if (!app.token) {
    stop("invalid");
    render();
    return;
  }
  connect();
}

start();
