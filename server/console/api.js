// REST client for the console: every request carries the experimenter token; errors keep the
// server's short `detail` so the UI can show it (and tests can match it).

const TOKEN_KEY = "sean-together.experimenter-token";

export class ApiError extends Error {
  constructor(status, detail) {
    super(typeof detail === "string" ? detail : JSON.stringify(detail));
    this.status = status;
    this.detail = detail;
  }
}

// sessionStorage: the token lives as long as this tab, never in a URL or a cookie.
export const auth = {
  get token() { return sessionStorage.getItem(TOKEN_KEY); },
  set token(value) {
    if (value) sessionStorage.setItem(TOKEN_KEY, value);
    else sessionStorage.removeItem(TOKEN_KEY);
  },
  onUnauthorized: () => {},
};

export async function api(method, path, body, { text = false, blob = false, token } = {}) {
  const headers = { Authorization: `Bearer ${token ?? auth.token ?? ""}` };
  let payload;
  if (body !== undefined) {
    headers["Content-Type"] = text ? "text/plain" : "application/json";
    payload = text ? body : JSON.stringify(body);
  }
  const response = await fetch(path, { method, headers, body: payload, cache: "no-store" });
  if (response.status === 401 && token === undefined) {
    auth.onUnauthorized();
    throw new ApiError(401, "invalid_token");
  }
  if (!response.ok) {
    let detail = response.statusText;
    try { detail = (await response.json()).detail ?? detail; } catch { /* not JSON */ }
    throw new ApiError(response.status, detail);
  }
  if (blob) return response.blob();
  return response.status === 204 ? null : response.json();
}
