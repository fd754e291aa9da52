// The dataset export from the console: start it on the server, show its progress, then offer the
// zip. The download is fetched with the token (never put in a URL) and handed over as a blob.

import { api, auth } from "./api.js";

// `notes`: what the console knows before the server says anything (e.g. "this session is still
// running"); they are listed with the export's own warnings.
export async function runExport(sessions, els, notes = []) {
  const { button, progress, status, link, warnings } = els;
  button.disabled = true;
  link.hidden = true;
  showWarnings(warnings, notes);
  progress.hidden = false;
  progress.removeAttribute("value"); // indeterminate until the first figures arrive
  status.textContent = "Exporting…";
  try {
    let job = await api("POST", "/api/exports", { sessions });
    while (job.status === "running") {
      await new Promise((resolve) => setTimeout(resolve, 300));
      job = await api("GET", `/api/exports/${job.id}`);
      if (job.total > 0) {
        progress.max = job.total;
        progress.value = job.done;
        status.textContent = `Exporting… ${job.done} of ${job.total} samples`;
      }
    }
    if (job.status === "failed") throw new Error(job.error || "the export failed");
    const response = await fetch(`/api/exports/${job.id}/download`, {
      headers: { Authorization: `Bearer ${auth.token}` }, cache: "no-store",
    });
    if (!response.ok) throw new Error(`download: HTTP ${response.status}`);
    link.href = URL.createObjectURL(await response.blob());
    link.download = `sean-together-${job.id}.zip`;
    link.hidden = false;
    progress.max = 1;
    progress.value = 1;
    const count = job.warnings.length;
    const warned = count ? `, with ${count} warning${count > 1 ? "s" : ""}` : "";
    status.textContent = `${job.samples} samples exported${warned}.`;
    showWarnings(warnings, [...notes, ...job.warnings]);
  } catch (error) {
    progress.hidden = true;
    status.textContent = `Export failed: ${error.message}`;
  } finally {
    button.disabled = false;
  }
}

function showWarnings(list, items) {
  if (!list) return;
  list.replaceChildren(...items.map((text) => {
    const li = document.createElement("li");
    li.textContent = text;
    return li;
  }));
  list.hidden = items.length === 0;
}
