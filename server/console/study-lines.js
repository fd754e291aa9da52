// The study editor's line finder: where each field of a study file is, so that the server's
// validation issues (which name fields, not lines: tomllib gives no positions) show next to their
// line. It is not a validating parser and reads no schedule: the server is the authority on what
// a study means (the countdown comes from the session state's `next`); this only has to find
// fields in files the server has seen.

// Field paths are spelled as the server names them (protocol/study.py):
// `behaviours.nav_stack.duration_s`, `transitions.nav_stack[0].to`, `questions[1].anchors`.
export function scanToml(text) {
  const lines = new Map(); // path -> 1-based line of its first appearance
  const values = new Map(); // path -> string | number | boolean, for scalar values
  const aot = new Map(); // arrays of tables: resolved path -> current index
  const n = text.length;
  let i = 0;
  let line = 1;

  const record = (path, at) => { if (path && !lines.has(path)) lines.set(path, at); };
  const join = (base, parts) => parts.reduce((p, k) => (p ? `${p}.${k}` : k), base);
  const skipWs = () => { while (i < n && (text[i] === " " || text[i] === "\t")) i++; };
  const skipToEol = () => { while (i < n && text[i] !== "\n") i++; };
  const skipBlank = () => { // whitespace, newlines and comments (inside arrays)
    for (;;) {
      skipWs();
      if (text[i] === "#") skipToEol();
      else if (text[i] === "\n") { i++; line++; } else if (text[i] === "\r") i++;
      else return;
    }
  };

  function readString() {
    const q = text[i];
    const triple = q.repeat(3);
    let s = "";
    if (text.startsWith(triple, i)) {
      i += 3;
      if (text[i] === "\n") { i++; line++; } // a newline right after the opening is trimmed
      while (i < n && !text.startsWith(triple, i)) {
        if (text[i] === "\n") line++;
        if (q === '"' && text[i] === "\\") { s += text[i + 1] ?? ""; i += 2; continue; }
        s += text[i++];
      }
      i += 3;
      return s;
    }
    i++;
    while (i < n && text[i] !== q && text[i] !== "\n") {
      if (q === '"' && text[i] === "\\") {
        const c = text[i + 1] ?? "";
        s += { n: "\n", t: "\t", '"': '"', "\\": "\\" }[c] ?? c;
        i += 2;
        continue;
      }
      s += text[i++];
    }
    if (text[i] === q) i++;
    return s;
  }

  function readKey() { // a dotted key -> its parts
    const parts = [];
    for (;;) {
      skipWs();
      if (text[i] === '"' || text[i] === "'") parts.push(readString());
      else {
        let s = "";
        while (i < n && /[A-Za-z0-9_-]/.test(text[i])) s += text[i++];
        if (!s) return parts;
        parts.push(s);
      }
      skipWs();
      if (text[i] !== ".") return parts;
      i++;
    }
  }

  function scalar(raw) {
    const s = raw.trim();
    if (s === "true" || s === "false") return s === "true";
    const num = s.replace(/_/g, "");
    if (/^[+-]?(\d+(\.\d+)?([eE][+-]?\d+)?|inf|nan)$/.test(num)) {
      if (num.endsWith("inf")) return num.startsWith("-") ? -Infinity : Infinity;
      if (num.endsWith("nan")) return NaN;
      return Number(num);
    }
    return s; // dates and anything else: as written
  }

  function readValue(path) {
    skipWs();
    const c = text[i];
    if (c === '"' || c === "'") { values.set(path, readString()); return; }
    if (c === "[") {
      i++;
      for (let index = 0; ; index++) {
        skipBlank();
        if (i >= n) return;
        if (text[i] === "]") { i++; return; }
        const item = `${path}[${index}]`;
        record(item, line);
        readValue(item);
        skipBlank();
        if (text[i] === ",") { i++; continue; }
        if (text[i] === "]") { i++; return; }
        return; // malformed: the server says where
      }
    }
    if (c === "{") {
      i++;
      for (;;) {
        skipWs();
        if (text[i] === "}") { i++; return; }
        const parts = readKey();
        skipWs();
        if (!parts.length || text[i] !== "=") return;
        i++;
        const p = join(path, parts);
        record(p, line);
        readValue(p);
        skipWs();
        if (text[i] === ",") { i++; continue; }
        if (text[i] === "}") i++;
        return;
      }
    }
    const start = i;
    while (i < n && !",]}\n#".includes(text[i])) i++;
    values.set(path, scalar(text.slice(start, i)));
  }

  let table = "";
  while (i < n) {
    skipWs();
    const c = text[i];
    if (c === "\n") { i++; line++; continue; }
    if (c === "\r") { i++; continue; }
    if (c === "#") { skipToEol(); continue; }
    if (c === "[") {
      const isArray = text[i + 1] === "[";
      i += isArray ? 2 : 1;
      const parts = readKey();
      let p = "";
      parts.forEach((k, j) => {
        p = p ? `${p}.${k}` : k;
        // A header below an array of tables belongs to its latest element.
        if ((j < parts.length - 1 || !isArray) && aot.has(p)) p = `${p}[${aot.get(p)}]`;
      });
      if (isArray) {
        const index = aot.has(p) ? aot.get(p) + 1 : 0;
        aot.set(p, index);
        record(p, line);
        p = `${p}[${index}]`;
      }
      record(p, line);
      table = p;
      skipToEol();
      continue;
    }
    const parts = readKey();
    skipWs();
    if (parts.length && text[i] === "=") {
      i++;
      const p = join(table, parts);
      record(p, line);
      readValue(p);
    }
    skipToEol();
  }
  return { lines, values };
}

// The line to show an issue at: the field's own line, or the nearest enclosing table or key
// that exists (a missing field is reported at the table it is missing from).
export function issueLine(field, message, lines) {
  if (field === "(file)") {
    const m = /line (\d+)/.exec(message || "");
    return { line: m ? Number(m[1]) : 1, exact: Boolean(m) };
  }
  let path = field;
  let exact = true;
  while (path && path !== "(study)") {
    if (lines.has(path)) return { line: lines.get(path), exact };
    exact = false;
    const cut = Math.max(path.lastIndexOf("."), path.lastIndexOf("["));
    path = cut > 0 ? path.slice(0, cut) : "";
  }
  return { line: 1, exact: false };
}
