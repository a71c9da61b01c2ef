// Which crop is on screen: the claimed queue (preloaded ahead), an edit, skip and back.
import { api, el, HttpError, pointsOf, prettyName } from "../common.js";
import { $, S, AHEAD, RECENT } from "./state.js";
import { hideBanner, showBanner, showNote, toast } from "./ui.js";
import { layout, render, updateInfo } from "./view.js";
import { drawLoupe } from "./loupe.js";
import { setOffline, sessionEnded } from "./outbox.js";
import { liveCheck, startReject } from "./save.js";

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
  let decoded = true;
  try { await img.decode(); } catch { decoded = false; }
  if (S.crop !== crop) return;  // another crop was asked for meanwhile
  crop.unreadable = crop.unreadable || (!decoded && !img.naturalWidth);
  if (crop.unreadable) { showUnreadable(crop); cropShown(crop); return; }
  crop.width = crop.width || img.naturalWidth;
  crop.height = crop.height || img.naturalHeight;
  $("stage").hidden = false;
  $("stage-msg").textContent = "";
  S.shownAt = performance.now();
  layout();
  render();
  if (S.points.every(Boolean)) liveCheck();
  if (S.mouse.over) drawLoupe(S.mouse.x, S.mouse.y);  // the loupe shows this crop, not the last
  cropShown(crop);
  if (crop.mode === "queue" && crop.claim_expires_at && Date.parse(crop.claim_expires_at) - Date.now() < 120000) renewClaim();
}

function cropShown(crop) {
  for (const fn of S.hooks.cropShown) {
    try { fn(crop); } catch (e) { console.error(e); }
  }
}

// A crop the browser cannot decode: say so, and offer what can be done with it.
function showUnreadable(crop) {
  $("stage").hidden = true;
  $("points").replaceChildren();  // nothing to place: the last crop's rows go too
  $("warnings").replaceChildren();
  const name = crop.image.split("/").pop();
  // The server sized it (a claim says how big it is): a reject can be saved; else only a skip.
  const rejectable = Boolean(crop.width) && !crop.readOnly;
  $("stage-msg").textContent = `${name} cannot be read: the image file does not decode.`;
  showBanner(`${name} cannot be read, so it cannot be labelled. ${rejectable ? "Reject it (it is not a usable cone crop) or skip it."
    : "Skip it; whoever keeps the store should replace or remove the file."}`, "", true);
  const acts = el("div", { class: "reasons" });
  if (rejectable) {
    const r = el("button", { class: "reason", type: "button", id: "unreadable-reject", text: "Reject…" });
    r.addEventListener("click", () => startReject());
    acts.append(r);
  }
  const k = el("button", { class: "reason", type: "button", id: "unreadable-skip", text: "Skip" });
  k.addEventListener("click", () => skip());
  acts.append(k);
  $("banner").append(acts);
  updateInfo();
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
  if (ann && ann.invalid) {
    crop.invalid = [].concat(ann.invalid);  // the schema's reasons, shown by showNote
    ann = null;
  }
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
  const name = crop.image.split("/").pop();
  // A crop already saved keeps its label: nothing is released, nothing handed to anyone.
  toast(crop.mode === "edit" || crop.annotation ? `Left ${name} as it was saved.` : `Skipped ${name}: released for someone else.`);
  forward();
}

/** After a save or a skip: the next newer of the crops Back walked to, else the queue. */
export function forward() {
  if (S.walk != null && S.walk + 1 < S.recent.length) {
    S.walk += 1;
    return openForEdit(S.recent[S.walk], { mine: true });
  }
  S.walk = null;
  return nextCrop();
}

/** Back: the crop this labeler saved before the one on screen (her last RECENT saves). */
export async function back() {
  let i = (S.walk ?? S.recent.length) - 1;
  if (S.walk == null && S.crop && S.recent[i] === S.crop.image) i -= 1;  // on screen already
  if (i < 0) {
    toast(S.recent.length ? `That is the oldest of the last ${RECENT} crops you saved.` : "No crop saved yet to go back to.");
    return;
  }
  if (S.crop && S.crop.mode === "queue" && !S.crop.done) S.queue.unshift(S.crop);
  S.walk = i;
  await openForEdit(S.recent[i], { mine: true });
}

const recentKey = () => `conedata.recent.v1:${S.me}`;

/** The labeler's last saves as this browser remembers them (they survive a reload). */
export function loadRecent() {
  try { S.recent = JSON.parse(localStorage.getItem(recentKey()) || "[]").slice(-RECENT); } catch { S.recent = []; }
}

/** Remember a save for Back; a crop Back walked to keeps its place in the walk. */
export function remember(image) {
  if (S.walk != null && S.recent[S.walk] === image) return;
  S.recent = S.recent.filter((x) => x !== image).concat([image]).slice(-RECENT);
  localStorage.setItem(recentKey(), JSON.stringify(S.recent));
}
