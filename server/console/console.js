// The experimenter console: REST for actions, a websocket (role "console") for live state.
// Plain JavaScript, no build step; the token lives in sessionStorage for this tab only.

const $ = (id) => document.getElementById(id);
const TOKEN_KEY = "sean-together.experimenter-token";
let token = sessionStorage.getItem(TOKEN_KEY);
let socket = null;
let current = null; // the open session's id
let lastState = null;

async function api(method, path, body) {
  const headers = { Authorization: `Bearer ${token}` };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const response = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  if (response.status === 401) { logout(); throw new Error("Not logged in"); }
  const type = response.headers.get("content-type") || "";
  const data = type.includes("json") ? await response.json() : await response.blob();
  if (!response.ok) {
    const detail = data && data.detail;
    throw new Error(typeof detail === "string" ? detail : JSON.stringify(detail));
  }
  return data;
}

function show(section) {
  for (const id of ["login", "sessions", "session"]) $(id).hidden = id !== section;
  $("logout").hidden = section === "login";
}

function logout() {
  sessionStorage.removeItem(TOKEN_KEY);
  token = null;
  closeSocket();
  show("login");
}

function seconds(ns) { return (ns / 1e9).toFixed(1) + " s"; }

// ---------------------------------------------------------------------------------- lists

async function loadSessions() {
  const [studies, sessions] = await Promise.all([api("GET", "/api/studies"), api("GET", "/api/sessions")]);
  $("create-study").replaceChildren(...studies.map((s) => new Option(`${s.name} (${s.id})`, s.id)));
  $("session-list").replaceChildren(...sessions.map((s) => {
    const row = document.createElement("tr");
    const link = document.createElement("a");
    link.href = `#session/${s.id}`;
    link.textContent = s.id;
    const cells = [link, s.participant.code, s.mode, s.state ? s.state.phase : s.status,
      new Date(s.created_at).toLocaleString()];
    for (const value of cells) {
      const cell = document.createElement("td");
      cell.append(value);
      row.append(cell);
    }
    return row;
  }));
}

// ---------------------------------------------------------------------------------- one session

async function openSession(id) {
  current = id;
  show("session");
  $("s-id").textContent = id;
  $("timeline").replaceChildren();
  const session = await api("GET", `/api/sessions/${id}`);
  renderState(session.state, session);
  if (session.state) {
    const creds = await api("GET", `/api/sessions/${id}/credentials`);
    $("join-url").href = creds.join_url;
    $("join-url").textContent = creds.join_url.replace(/#t=.*/, "#t=…");
    const png = await api("GET", `/api/sessions/${id}/join.png?box=8`);
    $("qr").src = URL.createObjectURL(png);
  }
  for (const event of await api("GET", `/api/sessions/${id}/events`)) {
    addTimeline(event.at_ns, event.kind, event.payload);
  }
  await loadPrompts();
  connect(id);
}

function renderState(state, session) {
  lastState = state;
  if (!state) {
    $("s-phase").textContent = session ? session.status : "–";
    return;
  }
  $("s-phase").textContent = state.phase;
  $("s-task").textContent = state.task_index < 0 ? "not started" :
    `${state.task_index + 1} of ${state.task_count} (${state.task_name})`;
  $("s-behaviour").textContent = state.behaviour || "–";
  $("s-active").textContent = seconds(state.active);
  $("s-answered").textContent = String(state.prompts_answered);
  $("s-prompt").textContent = state.prompt ? `${state.prompt.id} (${state.prompt.phase})` : "none";
}

async function loadPrompts() {
  const prompts = await api("GET", `/api/sessions/${current}/prompts`);
  $("prompt-list").replaceChildren(...prompts.map((p) => {
    const row = document.createElement("tr");
    const ratings = p.answers.map((a) => `${a.question_id} ${a.rating}`).join(", ");
    for (const value of [p.prompt_id, p.task_index + 1, p.phase, `${p.from_behaviour} → ${p.to_behaviour}`,
      p.outcome || "open", ratings]) {
      const cell = document.createElement("td");
      cell.textContent = value;
      row.append(cell);
    }
    return row;
  }));
}

function addTimeline(at, kind, data) {
  const item = document.createElement("li");
  const detail = kind === "note" ? data.text :
    kind === "behaviour" ? data.behaviour :
    kind === "pause" ? (data.prompt ? `prompt ${data.prompt.id} (${data.prompt.phase})` : "experimenter pause") :
    kind === "prompt_closed" ? `${data.prompt_id} ${data.outcome}` :
    kind === "task_ended" ? `task ${data.task_index + 1}: ${data.reason}` :
    kind === "session_ended" ? data.reason : (data && data.text) || "";
  item.textContent = `${new Date(at / 1e6).toLocaleTimeString()}  ${kind}  ${detail}`;
  item.dataset.kind = kind;
  $("timeline").prepend(item);
}

// ---------------------------------------------------------------------------------- live

function closeSocket() {
  if (socket) { socket.onclose = null; socket.close(); socket = null; }
}

function connect(id) {
  closeSocket();
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${scheme}://${location.host}/ws?session=${encodeURIComponent(id)}`);
  socket = ws;
  ws.onopen = () => ws.send(JSON.stringify({ type: "hello", version: 1, role: "console", token, client: "console/0.1" }));
  ws.onmessage = (event) => {
    const msg = JSON.parse(event.data);
    if (msg.type === "welcome") renderState(msg.state);
    else if (msg.type === "state") renderState(msg.state);
    else if (msg.type === "log") {
      addTimeline(msg.at, msg.kind, msg.data);
      if (msg.kind === "prompt_closed" || msg.kind === "pause") loadPrompts();
    }
  };
  ws.onclose = (event) => {
    if (socket !== ws || current !== id) return;
    if (event.code === 1000) { openSessionStatic(id); return; }
    setTimeout(() => current === id && connect(id), 1000);
  };
}

async function openSessionStatic(id) {
  const session = await api("GET", `/api/sessions/${id}`);
  renderState(session.state, session);
  await loadPrompts();
}

// ---------------------------------------------------------------------------------- wiring

$("login-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  token = $("token").value.trim();
  try {
    await api("GET", "/api/sessions");
    sessionStorage.setItem(TOKEN_KEY, token);
    $("login-error").textContent = "";
    route();
  } catch (error) {
    $("login-error").textContent = "That token was not accepted.";
    show("login");
  }
});

$("logout").addEventListener("click", logout);
$("back").addEventListener("click", (event) => { event.preventDefault(); location.hash = ""; });

$("create-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const body = { study_id: $("create-study").value, mode: $("create-mode").value };
  if ($("create-code").value) body.participant_code = $("create-code").value;
  try {
    const session = await api("POST", "/api/sessions", body);
    location.hash = `#session/${session.id}`;
  } catch (error) {
    $("create-error").textContent = error.message;
  }
});

for (const button of document.querySelectorAll("[data-action]")) {
  button.addEventListener("click", async () => {
    if (button.dataset.confirm && !confirm(button.dataset.confirm)) return;
    try {
      const session = await api("POST", `/api/sessions/${current}/${button.dataset.action}`);
      $("action-error").textContent = "";
      renderState(session.state, session);
    } catch (error) {
      $("action-error").textContent = error.message;
    }
  });
}

$("note-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const text = $("note-text").value.trim();
  if (!text) return;
  await api("POST", `/api/sessions/${current}/notes`, { text });
  $("note-text").value = "";
});

function route() {
  if (!token) { show("login"); return; }
  const match = location.hash.match(/^#session\/(.+)$/);
  if (match) openSession(match[1]).catch((e) => { $("action-error").textContent = e.message; });
  else { current = null; closeSocket(); show("sessions"); loadSessions(); }
}

window.addEventListener("hashchange", route);
route();
