// Session reports and CSV exports, downloaded from the blind panel's results area.
//
// Usage (from blind.js, once the panel exists):
//
//   import { wireReports } from "/reports.js";
//   const reports = wireReports({ sessionId: () => (finished ? session.id : null) });
//   reports.refresh();  // optional: after the session shown changes
//
// wireReports({ sessionId }) wires the click handlers of the four buttons in
// #blind-results: #report-pdf, #report-html, #trials-csv and #results-csv (a button
// missing from the page is skipped). `sessionId()` answers the id of the finished
// session whose files the buttons fetch, or null: while it is null the buttons are
// disabled. The buttons are re-checked on every click and whenever #blind-results is
// shown, hidden or redrawn; `refresh()` re-checks them at once.
//
// Each file comes through `api()` (the token in the Authorization header, never in a
// URL) as a blob, saved under the server's file name with an <a download> click. A
// refusal (409 for a session still running, 404) is shown in the message area with the
// server's words.

import { api, failed } from "/lib.js";

const DOWNLOADS = {
  "report-pdf": { what: "report.pdf", label: "the PDF report" },
  "report-html": { what: "report.html", label: "the HTML report" },
  "trials-csv": { what: "trials.csv", label: "the trials CSV" },
  "results-csv": { what: "results.csv", label: "the results CSV" },
};
// Some browsers read the blob after the click has returned: keep its URL a while.
const REVOKE_AFTER_MS = 30000;

/** The file name in a Content-Disposition header, else `fallback`. */
export function filenameOf(response, fallback) {
  const header = response.headers.get("content-disposition") || "";
  const match = /filename="([^"]+)"/.exec(header);
  return match ? match[1] : fallback;
}

/** Fetch `path` with the token and save the answer as a file. */
export async function download(path, fallback) {
  const response = await api("GET", path);
  // api() answers JSON bodies parsed; every route here answers a file, so a Response.
  if (!(response instanceof Response)) throw new Error(`${path} did not answer a file`);
  const url = URL.createObjectURL(await response.blob());
  const link = document.createElement("a");
  link.href = url;
  link.download = filenameOf(response, fallback);
  link.hidden = true;
  document.body.append(link);
  link.click();
  link.remove();
  setTimeout(() => URL.revokeObjectURL(url), REVOKE_AFTER_MS);
}

/** Where a button's file is: the session's own, except the results CSV, which follows
 * the results' scope selector (this session, this subject's sessions, everyone's). */
function pathOf(what, id, subjectId) {
  const scope = document.getElementById("results-scope")?.value ?? "session";
  if (what === "results.csv" && scope === "subject" && subjectId !== null) {
    return `/api/blind-results.csv?subject_id=${subjectId}`;
  }
  if (what === "results.csv" && scope === "all") return "/api/blind-results.csv";
  return `/api/blind-sessions/${id}/${what}`;
}

export function wireReports({ sessionId, subjectId = () => null }) {
  const buttons = Object.keys(DOWNLOADS)
    .map((id) => document.getElementById(id))
    .filter(Boolean);
  const busy = new Set();
  const current = () => {
    const id = sessionId();
    return id === null || id === undefined ? null : id;
  };
  const refresh = () => {
    const id = current();
    for (const button of buttons) button.disabled = id === null || busy.has(button.id);
  };

  for (const button of buttons) {
    const { what, label } = DOWNLOADS[button.id];
    button.addEventListener("click", async () => {
      const id = current();
      if (id === null || busy.has(button.id)) return refresh();
      busy.add(button.id);
      button.setAttribute("aria-busy", "true");
      refresh();
      try {
        await download(pathOf(what, id, subjectId()), `exoworlds-session-${id}-${what}`);
      } catch (error) {
        failed(`Downloading ${label}`, error);
      } finally {
        busy.delete(button.id);
        button.removeAttribute("aria-busy");
        refresh();
      }
    });
  }

  // blind.js shows #blind-results when a session finishes and redraws it for another:
  // follow it, so the buttons never offer a session that is not finished.
  const area = document.getElementById("blind-results");
  if (area) {
    new MutationObserver(refresh).observe(area, {
      attributes: true,
      attributeFilter: ["hidden"],
      childList: true,
      subtree: true,
    });
  }
  refresh();
  return { refresh };
}
