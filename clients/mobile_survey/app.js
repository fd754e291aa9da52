// The participant's survey page (role "phone", docs/wire-protocol.md). It joins with the token in
// the URL fragment, says "Follow the robot" while the robot navigates, shows the open prompt's
// questions, and makes sure every submitted answer reaches the server: an answer stays in
// localStorage until the server acknowledges it, across lost Wi-Fi, locked screens and reloads.

const PROTOCOL_VERSION = 1;
const CLIENT_NAME = "mobile-survey/0.1";

const BACKOFF_BASE_MS = 250;
const BACKOFF_CAP_MS = 4000;
// A ping at least every 2 s: the server closes a client it has not heard from in about 6 s, and
// the experimenter's console shows how long ago each client was heard.
const PING_EVERY_MS = 1500; // checked on 500 ms ticks: never more than 2 s apart
const TICK_MS = 500;
const PROBE_TIMEOUT_MS = 4000; // give the socket up if nothing comes back in time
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
  participantCode: null, // what the page shows (P07); the internal id is never shown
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
  ready: false, // the participant has tapped the page: vibrate and the wake lock are allowed
  lastPingAt: 0,
  arrowing: false, // a choice made with the arrow keys keeps focus in its question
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
  app.lastPingAt = performance.now();
  if (send({ type: "ping", id, t0 })) app.pings.set(id, t0);
  for (const old of app.pings.keys()) if (old < id - 8) app.pings.delete(old); // lost pongs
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
  } else if (!app.probeDeadline && now - app.lastPingAt >= PING_EVERY_MS) {
    probe(); // every keepalive ping is also a probe: a dead socket is noticed within 4 s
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
  app.participantCode = msg.participant_code ?? null;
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
  if (app.ready) requestWakeLock();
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
  if (!answered && !app.vibrated.has(prompt.id) && document.visibilityState === "visible") {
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

// An answer refused because its prompt is no longer open: another prompt is (prompt_not_open),
// none is (not_allowed_now), or the session is over (session_not_running). A duplicate of an
// answer the server has gets an ack instead, so nothing is lost by dropping these.
const GONE = new Set(["prompt_not_open", "not_allowed_now", "session_not_running"]);

function serverError(msg) {
  if (msg.ref !== "answer") {
    console.warn("server error", msg.code, msg.message);
    return;
  }
  // Errors carry no prompt id; the server answers in order, so it is the oldest answer in flight.
  const promptId = app.inflight.shift();
  if (promptId == null) return;
  if (GONE.has(msg.code)) {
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
  if (app.clockSamples.length >= CLOCK_PROBES) return; // a keepalive ping, not a clock probe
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

// One compact 1-5 scale per question, its two end anchors under it: three questions and Submit
// fit one phone screen. Native radio inputs make each question one tab stop with arrow keys
// inside; a screen reader reads the question (the legend), then each choice as "4, Somewhat
// competent" (the number and its anchor), checked or not.
function buildForm(prompt) {
  const form = $("prompt-form");
  form.dataset.promptId = prompt.id;
  const box = $("questions");
  box.replaceChildren();
  const total = prompt.questions.length;
  prompt.questions.forEach((q, i) => {
    const fieldset = el("fieldset", "q");
    fieldset.dataset.questionId = q.id;
    const legend = el("legend", "q-text");
    const num = el("span", "q-num");
    num.append(el("span", "q-of", `Question ${i + 1} of ${total}`));
    const chosen = el("span", "chosen");
    chosen.setAttribute("aria-hidden", "true"); // the checked radio says it already
    num.append(chosen);
    legend.append(num, q.text);
    const scale = el("div", "scale");
    q.anchors.forEach((anchor, j) => {
      const rating = j + 1;
      const input = el("input", "choice-input");
      Object.assign(input, { type: "radio", name: `q-${q.id}`, value: String(rating),
        id: `q-${q.id}-${rating}` });
      input.dataset.rating = String(rating);
      input.setAttribute("aria-label", `${rating}, ${anchor}`);
      input.addEventListener("change", () => choose(q.id, rating));
      const label = el("label", "choice");
      label.htmlFor = input.id;
      label.dataset.rating = String(rating);
      label.textContent = String(rating);
      scale.append(input, label);
    });
    scale.addEventListener("keydown", (event) => {
      if (event.key.startsWith("Arrow")) app.arrowing = true;
    });
    scale.addEventListener("keyup", () => { app.arrowing = false; });
    const ends = el("div", "ends");
    ends.setAttribute("aria-hidden", "true"); // each choice's label already carries its anchor
    ends.append(el("span", "end-low", q.anchors[0]), el("span", "end-high", q.anchors.at(-1)));
    fieldset.append(legend, scale, ends);
    box.append(fieldset);
  });
}

function el(tag, className, text) {
  const node = document.createElement(tag);
  if (className) node.className = className;
  if (text !== undefined) node.textContent = text;
  return node;
}

function choose(questionId, rating) {
  const prompt = app.prompt;
  if (!prompt) return;
  app.ratings = { ...app.ratings, [questionId]: rating };
  store.set(draftKey(app.sessionId, prompt.id), app.ratings); // survives a reload mid-answer
  render();
  if (app.arrowing) return; // still moving through this question's choices
  // On to the next unanswered question (after this one first), or to Submit when all are in.
  const at = prompt.questions.findIndex((q) => q.id === questionId);
  const order = [...prompt.questions.slice(at + 1), ...prompt.questions.slice(0, at)];
  const next = order.find((q) => app.ratings[q.id] == null);
  const target = next
    ? document.querySelector(`#questions fieldset[data-question-id="${CSS.escape(next.id)}"] input`)
    : $("submit");
  const behavior = matchMedia("(prefers-reduced-motion: reduce)").matches ? "auto" : "smooth";
  target?.focus({ preventScroll: true });
  const scrollTo = next ? target?.closest("fieldset") : $("submit");
  scrollTo?.scrollIntoView({ behavior, block: next ? "nearest" : "end" });
}

// The server sends the answer_ack before the prompt_closed and the new state it caused, so
// "Sending…" rests on the stored answer, not on the prompt still being open, and an acknowledged
// answer whose prompt is not closed yet shows "thanks".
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
  $("ready").hidden = app.ready;
  $("ready-done").hidden = !app.ready;
  if (app.ready) {
    const awake = app.wakeLock && !app.wakeLock.released;
    const text = awake ? "Ready. This phone will buzz for questions; its screen stays on."
      : "Ready. This phone will buzz for questions. Keep its screen on.";
    if ($("ready-done").textContent !== text) $("ready-done").textContent = text;
  }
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
    const q = prompt.questions.find((x) => x.id === fieldset.dataset.questionId);
    const chosen = app.ratings[q.id];
    fieldset.classList.toggle("answered", chosen != null);
    for (const input of fieldset.querySelectorAll("input")) {
      input.checked = Number(input.dataset.rating) === chosen;
    }
    fieldset.querySelector(".chosen").textContent = chosen != null ? q.anchors[chosen - 1] : "";
  }
  const total = prompt.questions.length;
  const done = prompt.questions.filter((q) => app.ratings[q.id] != null).length;
  $("submit").disabled = done < total;
  // The recap: what will be sent, in the anchors' words, just above Submit.
  const recap = $("recap");
  recap.hidden = done < total;
  if (done === total) {
    recap.replaceChildren(...prompt.questions.map((q) => {
      const item = el("li", "", q.anchors[app.ratings[q.id] - 1]);
      item.dataset.questionId = q.id;
      item.prepend(el("span", "recap-n", String(app.ratings[q.id])));
      return item;
    }));
  }
  $("submit-hint").textContent = done < total ? `${done} of ${total} answered` : "Your answers:";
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
  const who = $("participant");
  who.hidden = !app.participantCode;
  if (app.participantCode && who.textContent !== app.participantCode) {
    who.textContent = app.participantCode;
    who.setAttribute("aria-label", `Participant ${app.participantCode}`);
  }
  document.body.dataset.screen = screen;
  if (screen === app.screen) return;
  app.screen = screen;
  for (const section of document.querySelectorAll("section.screen")) {
    section.hidden = section.dataset.screen !== screen;
  }
  window.scrollTo(0, 0);
  document.querySelector(`section[data-screen="${screen}"] h1`)?.focus({ preventScroll: true });
}

// Keep the screen on while the study runs, where the browser allows it: only in a secure context
// (HTTPS, docs/console.md), and only once the participant has tapped the page. A lock the browser
// drops (page hidden) is asked for again when the page is visible.
async function requestWakeLock() {
  if (!app.ready || !("wakeLock" in navigator) || document.visibilityState !== "visible"
      || app.stopped) return;
  if (app.wakeLock && !app.wakeLock.released) return;
  try {
    app.wakeLock = await navigator.wakeLock.request("screen");
    app.wakeLock.addEventListener("release", render);
  } catch {
    app.wakeLock = null;
  }
  render();
}

// The first tap: from now on the page may buzz (browsers block vibrate until the user has
// interacted) and hold the wake lock. A tap on a choice counts as well.
function markReady() {
  if (app.ready) return;
  app.ready = true;
  try {
    navigator.vibrate?.(40); // a short buzz: the phone confirms it will buzz for questions
  } catch {}
  requestWakeLock();
  render();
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
  $("ready-button").addEventListener("click", () => {
    markReady();
    $("ready-done").focus?.();
  });
  document.addEventListener("pointerdown", markReady, { capture: true, once: true });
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
  setInterval(tick, TICK_MS);

  if (!app.token) {
    stop("invalid");
    render();
    return;
  }
  connect();
}

start();
