// Saving, rejecting and the geometry check that may hold a save for the labeler to confirm.
import { api, el, prettyName } from "../common.js";
import { $, S, CONFIRM_CODES, nextIndex, snapshot } from "./state.js";
import { showBanner, hideBanner, toast, coarse } from "./ui.js";
import { render } from "./view.js";
import { enqueue, pending } from "./outbox.js";
import { nextCrop, forward, remember } from "./crops.js";

async function checkGeometry() {
  if (!S.points.every(Boolean)) { S.warnings = []; return { warnings: [], swap: false }; }
  const seq = ++S.geomSeq;
  const crop = S.crop;
  try {
    const r = await api("POST", "/api/geometry", {
      json: { keypoints: S.points.map((p) => [p.x, p.y]), visibility: S.points.map((p) => p.v), width: S.crop.width, height: S.crop.height, color: S.color },
      timeout: 2000,
    });
    // An answer that comes after the crop was saved and left belongs to that crop, not this one.
    if (seq === S.geomSeq && S.crop === crop) S.warnings = r.body.warnings;
    return r.body;
  } catch {
    return { warnings: [], swap: false, offline: true };  // no server: save anyway, review catches it
  }
}

export async function liveCheck() {
  await checkGeometry();
  render();
}

// Six points set at once (the sixth click, a model draft accepted): check, then save unless a
// warning holds the save. Until the check answers, Enter waits for it instead of saving.
export async function finish() {
  const crop = S.crop;
  S.checking = crop;
  let report;
  try {
    report = await checkGeometry();
  } finally {
    if (S.checking === crop) S.checking = null;
  }
  if (S.crop !== crop) return;
  render();
  // Any warning holds the save for one Enter, so the labeler reads it before the next crop.
  const warnings = report.warnings || [];
  if (warnings.length) {
    const serious = warnings.some((w) => CONFIRM_CODES.has(w.code));
    S.confirm = warnings;
    const swap = warnings.some((w) => w.code === S.tpl.swap_code);
    showBanner(
      `${swap ? "Left and right look swapped." : serious ? "This cone looks implausible." : "Check before saving:"} ${warnings.map((w) => w.message).join("; ")}`,
      coarse() ? "<b>Save</b> save as is · <b>Undo</b> undo · drag a point to fix"
        : swap ? "<kbd>F</kbd> flip left/right and save · <kbd>Enter</kbd> save as is · <kbd>Z</kbd> undo · drag to fix"
          : "<kbd>Enter</kbd> save as is · <kbd>Z</kbd> undo · drag or <kbd>1</kbd>–<kbd>6</kbd> to fix",
      serious,
    );
    return;
  }
  save();
}

export function whyNotSave() {
  const n = S.points.filter(Boolean).length;
  const i = nextIndex();
  const next = i == null ? "" : `; next is ${i + 1} ${prettyName(S.tpl.keypoints[i])}`;
  toast(`Not saved: ${n} of 6 points placed${next}. ${coarse() ? "Tap Not in crop for a point not in the crop, or Reject" : "Press X for a point not in the crop, or R to reject the crop"}.`, "error");
}

export function flipLeftRight() {
  snapshot();
  S.points = S.tpl.flip_idx.map((j) => S.points[j]);
  S.confirm = null;
  hideBanner();
  render();
}

function elapsed() {
  return Math.round((performance.now() - S.shownAt) / 100) / 10;
}

export function save() {
  if (!S.crop) return;
  if (!S.points.every(Boolean)) { whyNotSave(); return; }
  const body = {
    status: "labeled",
    keypoints: S.points.map((p) => (p.v === 0 ? [0, 0] : [p.x, p.y])),
    visibility: S.points.map((p) => p.v),
    color: S.color,
  };
  for (const fn of S.hooks.beforeSave) {
    try { fn(body, S.crop); } catch (e) { console.error(e); }
  }
  commit(body);
}

export function reject(reason) {
  if (!S.crop) return;
  commit({ status: "rejected", reject_reason: reason, color: S.color });
}

export function readOnly() {
  if (!S.crop || !S.crop.readOnly) return false;
  toast(`Read only: ${S.crop.annotation.labeler} labelled this crop; only reviewers may edit it.`, "error");
  return true;
}

function commit(body) {
  if (readOnly()) return;
  const crop = S.crop;
  crop.done = true;
  delete S.drafts[crop.image];
  enqueue(crop.image, body, elapsed());
  remember(crop.image);
  S.lastSaved = { ...crop, img: undefined, ready: undefined, etag: S.etags[crop.image] || crop.etag };
  const what = body.status === "rejected" ? `Rejected ${crop.image.split("/").pop()} (${prettyName(body.reject_reason)})` : `Saved ${crop.image.split("/").pop()}`;
  toast($("offline").hidden ? what : `${what}: queued until the server is back`, "ok");
  if (crop.mode === "edit" && new URLSearchParams(location.search).has("image")) {
    history.replaceState(null, "", location.pathname);
  }
  if (crop.mode === "edit" && S.returnTo) { backToReview(crop.image); return; }
  forward();
}

// An edit opened from Review goes back there once the save is on the server.
async function backToReview(image) {
  const target = S.returnTo;
  S.refused.delete(image);
  const deadline = Date.now() + 10000;
  while (pending(image) && Date.now() < deadline) {
    await new Promise((r) => setTimeout(r, 50));
  }
  if (S.refused.has(image)) return;  // the error stays on screen, and so does the crop
  if (pending(image)) {
    toast("Saved on this device; it is sent when the server is back.", "error");
    S.returnTo = null;
    nextCrop();
    return;
  }
  location.href = target;
}

export function startReject() {
  S.rejectMode = true;
  const b = $("banner");
  b.replaceChildren(el("div", { text: coarse() ? "Reject this crop: tap the reason, or Cancel"
    : "Reject this crop: press the reason's digit or click it (Esc or Cancel cancels)" }));
  const reasons = el("div", { class: "reasons" });
  S.tpl.reject_reasons.forEach((r, i) => {
    const k = el("button", { class: "reason", type: "button" });
    k.append(el("kbd", { text: String(i + 1) }), ` ${prettyName(r)}`);
    k.addEventListener("click", () => { hideBanner(); reject(r); });
    reasons.append(k);
  });
  const cancel = el("button", { class: "reason cancel", type: "button", id: "reject-cancel", text: "Cancel" });
  cancel.addEventListener("click", () => hideBanner());
  reasons.append(cancel);
  b.append(reasons);
  b.classList.add("danger");
  b.hidden = false;
}
