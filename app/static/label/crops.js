// Which crop is on screen: the claimed queue (preloaded ahead), an edit, skip and back.
import { api, HttpError, pointsOf, prettyName } from "../common.js";
import { $, S, AHEAD } from "./state.js";
import { hideBanner, showNote, toast } from "./ui.js";
import { layout, render, updateInfo } from "./view.js";
import { drawLoupe } from "./loupe.js";
import { setOffline, sessionEnded } from "./outbox.js";
import { liveCheck } from "./save.js";

function heldImages() {
  return [S.crop && S.crop.image, ...S.queue.map((c) => c.image), ...S.outbox.map((i) => i.image),
    ...S.skipped.slice(-40)].filter(Boolean);
}

function preload(crop) {
  crop.img = new Image();
  crop.img.src = crop.url;
  crop.ready = crop.img.decode().catch(() => {});
  return crop;
}

export async function fill() {
  if (S.filling) return;
  S.filling = true;
  try {
    while (S.queue.length < AHEAD) {
      const r = await api("POST", "/api/next", { json: { exclude: heldImages() } });
      if (r.status === 204) { S.exhausted = true; break; }
      if (S.queue.some((c) => c.image === r.body.image) || (S.crop && S.crop.image === r.body.image)) break;
      S.exhausted = false;
      S.queue.push(preload({ ...r.body, mode: "queue", etag: r.body.etag || null }));
    }
  } catch (e) {
    if (e instanceof TypeError || (e.status >= 500)) setOffline(true);
    if (e.status === 401) sessionEnded();
  } finally {
    S.filling = false;
    updateInfo();
  }
}

export async function nextCrop() {
  if (!S.queue.length) await fill();
  const crop = S.queue.shift();
  if (!crop) {
    showEmpty();
    setTimeout(() => { if (!S.crop) nextCrop(); }, S.exhausted ? 20000 : 3000);
    return;
  }
  // A crop a reviewer returned comes with its points (and the note, shown by show()).
  const a = crop.annotation;
  await show(crop, a && a.status === "labeled" ? { points: pointsOf(a), color: a.color } : {});
  fill();
}

function showEmpty() {
  S.crop = null;
  $("crop").removeAttribute("src");
  $("stage").hidden = true;
  $("stage-msg").textContent = S.exhausted
    ? "Nothing left to label: every crop is labelled or claimed by someone. Checking again shortly."
    : "Waiting for the server…";
  updateInfo();
}

// Points placed on a crop that is left unsaved (B, a review edit) wait for the labeler's return.
function stashDraft() {
  const c = S.crop;
  if (!c || c.done) return;
  if (S.points.some(Boolean)) S.drafts[c.image] = { points: S.points, color: S.color, history: S.history };
  else delete S.drafts[c.image];
}

export async function show(crop, { points = null, color = null } = {}) {
  if (S.crop !== crop) stashDraft();
  const draft = points ? null : S.drafts[crop.image];
  delete S.drafts[crop.image];
  S.crop = crop;
  S.points = draft ? draft.points : points || [null, null, null, null, null, null];
  S.selected = null;
  S.lastTouched = null;
  S.history = draft ? draft.history : [];
  S.future = [];
  S.warnings = [];
  S.confirm = null;
  S.rejectMode = false;
  S.zoom = null;  // each crop opens fitted, whatever the last one was zoomed to
  S.color = (draft && draft.color) || color || crop.color || "unknown_cone";
  hideBanner();
  showNote(crop);
  const img = $("crop");
  img.src = crop.url;
  try { await img.decode(); } catch { /* shown when it arrives */ }
  crop.width = crop.width || img.naturalWidth;
  crop.height = crop.height || img.naturalHeight;
  $("stage").hidden = false;
  $("stage-msg").textContent = "";
  S.shownAt = performance.now();
  layout();
  render();
  if (S.points.every(Boolean)) liveCheck();
  if (S.mouse.over) drawLoupe(S.mouse.x, S.mouse.y);  // the loupe shows this crop, not the last
  for (const fn of S.hooks.cropShown) {
    try { fn(crop); } catch (e) { console.error(e); }
  }
  if (crop.mode === "queue" && crop.claim_expires_at && Date.parse(crop.claim_expires_at) - Date.now() < 120000) renewClaim();
}

export async function renewClaim() {
  if (!S.crop || S.crop.mode !== "queue") return;
  try {
    const r = await api("PUT", `/api/claims/${S.crop.image}`);
    S.crop.claim_expires_at = r.body.claim_expires_at;
  } catch (e) {
    if (e.status === 409) toast("Your claim on this crop ran out and someone else took it; skipping.", "error"), nextCrop();
  }
}

// `mine`: the labeler's own labeling of it (Back), wherever the server keeps it, not the crop's.
export async function openForEdit(image, { mine = false } = {}) {
  const url = `/api/images/${image}`;
  const crop = { image, url, width: null, height: null, mode: "edit", etag: null };
  const pending = S.outbox.find((it) => it.image === image);
  let ann = pending ? pending.body : null;
  if (!pending) {
    try {
      const r = await api("GET", `/api/annotations/${image}${mine ? "?mine=1" : ""}`);
      ann = r.body;
      crop.etag = r.etag;
    } catch (e) {
      if (!(e instanceof HttpError && e.status === 404)) throw e;
    }
  } else {
    crop.etag = S.etags[image] || null;
  }
  if (ann && ann.invalid) ann = null;
  crop.annotation = ann;
  // A labeler may look at another labeler's crop but not change it: the server would refuse.
  crop.readOnly = Boolean(S.role === "labeler" && ann && ann.labeler && ann.labeler !== S.me);
  await show(crop, { points: ann && ann.status === "labeled" ? pointsOf(ann) : null, color: ann && ann.color });
  if (ann && ann.status === "rejected") toast(`Rejected as ${prettyName(ann.reject_reason)}. Place points to label it instead.`);
}

export async function skip() {
  const crop = S.crop;
  if (!crop) return;
  crop.done = true;
  delete S.drafts[crop.image];
  if (crop.mode === "queue") {
    S.skipped.push(crop.image);
    api("DELETE", `/api/claims/${crop.image}?skip=1`).catch(() => {});
  }
  toast(`Skipped ${crop.image.split("/").pop()}: released for someone else.`);
  nextCrop();
}

export async function back() {
  if (!S.lastSaved || (S.crop && S.crop.image === S.lastSaved.image)) return;
  if (S.crop && S.crop.mode === "queue") S.queue.unshift(S.crop);
  await openForEdit(S.lastSaved.image, { mine: true });
}
