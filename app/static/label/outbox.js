// The outbox: saves survive a dead network, a 503 and a reload (kept in localStorage, sent in order).
import { api, getSession, HttpError } from "../common.js";
import { $, S, OUTBOX_KEY } from "./state.js";
import { toast } from "./ui.js";
import { resolveConflict } from "./conflict.js";

export function loadOutbox() {
  try { S.outbox = JSON.parse(localStorage.getItem(OUTBOX_KEY) || "[]"); } catch { S.outbox = []; }
}

export function saveOutbox() {
  localStorage.setItem(OUTBOX_KEY, JSON.stringify(S.outbox));
  const n = S.outbox.length;
  $("pending").hidden = n === 0;
  $("pending").textContent = `${n} pending`;
}

export function enqueue(image, body, seconds) {
  const waiting = S.outbox.find((it) => it.image === image && !it.sending);
  if (waiting) {
    waiting.body = body;      // not sent yet: the newer version replaces it, same precondition
    waiting.seconds = seconds;
  } else {
    const known = S.crop && S.crop.image === image ? S.crop.etag : S.etags[image];
    const inflight = S.outbox.some((it) => it.image === image);
    S.outbox.push({
      id: `${Date.now()}-${Math.random().toString(36).slice(2)}`, image, body, seconds,
      // Behind an unsent save of the same crop: use whatever ETag that save gets.
      mode: known || inflight ? "update" : "create", etag: inflight ? null : known || null,
    });
  }
  saveOutbox();
  flush();
}

function scheduleRetry() {
  clearTimeout(S.retryTimer);
  S.retryTimer = setTimeout(flush, S.retryMs);
  S.retryMs = Math.min(S.retryMs * 2, 8000);
}

export async function flush() {
  if (S.flushing) return;
  S.flushing = true;
  try {
    while (S.outbox.length) {
      const item = S.outbox[0];
      item.sending = true;
      const etag = item.mode === "update" ? item.etag || S.etags[item.image] : null;
      const headers = etag ? { "If-Match": `"${etag}"` } : { "If-None-Match": "*" };
      if (item.seconds != null) headers["X-Labeling-Seconds"] = String(item.seconds);
      let done = false;
      try {
        const r = await api("PUT", `/api/annotations/${item.image}`, { json: item.body, headers });
        S.etags[item.image] = r.body.etag;
        if (S.crop && S.crop.image === item.image) S.crop.etag = r.body.etag;
        if (S.lastSaved && S.lastSaved.image === item.image) S.lastSaved.etag = r.body.etag;
        done = true;
        setOffline(false);
      } catch (e) {
        item.sending = false;
        if (e instanceof TypeError || (e instanceof HttpError && [502, 503, 504].includes(e.status))) {
          setOffline(true);
          saveOutbox();
          scheduleRetry();
          return;
        }
        if (e.status === 403 && /CSRF/.test(e.message)) {
          await getSession().catch(() => {});
          if (!item.csrfRetried) { item.csrfRetried = true; continue; }
        }
        if (e.status === 401) {
          toast("Your session ended: log in again; your saves are kept.", "error");
          saveOutbox();
          setTimeout(sessionEnded, 1500);
          return;
        }
        if (e.status === 412) {
          const choice = await resolveConflict(item, e.body || {});
          if (choice === "mine") {
            item.mode = e.body && e.body.etag ? "update" : "create";
            item.etag = (e.body && e.body.etag) || null;
            saveOutbox();
            continue;
          }
          done = true;
          if (e.body && e.body.etag) S.etags[item.image] = e.body.etag;
        } else {
          const details = e.body && e.body.details ? `: ${[].concat(e.body.details).join("; ")}` : "";
          toast(`Not saved ${item.image.split("/").pop()}: ${e.message}${details}`, "error");
          S.refused.add(item.image);
          done = true;
        }
      }
      if (done) {
        S.outbox.shift();
        // A save queued behind this one for the same crop now knows its ETag.
        for (const it of S.outbox) if (it.image === item.image && it.mode === "update" && !it.etag) it.etag = S.etags[item.image];
        S.retryMs = 1000;
        saveOutbox();
      }
    }
  } finally {
    S.flushing = false;
  }
}

/** Whether a save of `image` is still waiting in the outbox. */
export const pending = (image) => S.outbox.some((it) => it.image === image);

// Logged out (expired session, user removed, server restarted with another key): the outbox
// stays in localStorage and is sent after the next login.
export function sessionEnded() {
  if (document.body.dataset.noAuth === "1") { location.reload(); return; }
  location.href = `/login?next=${encodeURIComponent(location.pathname + location.search)}`;
}

export function setOffline(off) {
  $("offline").hidden = !off;
}
