// Messages on the label page: the banner over the crop, the review note, toasts.
import { el } from "../common.js";
import { $, S } from "./state.js";

export function showBanner(text, keysHtml, danger = false) {
  S.rejectMode = false;  // another message replaces the reject prompt, and the mode with it
  const b = $("banner");
  b.replaceChildren(el("div", { text }));
  if (keysHtml) {
    const k = el("div", { class: "hint" });
    k.innerHTML = keysHtml;  // static markup only, never user text
    b.append(k);
  }
  b.classList.toggle("danger", danger);
  b.hidden = false;
}

export function hideBanner() {
  S.rejectMode = false;  // the banner is reject mode's only sign: once hidden, the mode is over
  $("banner").hidden = true;
}

let toastTimer = null;
export function toast(text, kind = "") {
  const t = $("toast");
  t.textContent = text;
  t.className = `toast ${kind}`;
  t.hidden = false;
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => { t.hidden = true; }, kind === "error" ? 8000 : 2500);
}

export function showNote(crop) {
  const note = $("review-note");
  const a = crop.annotation;
  const lines = [];
  if (a && a.review && a.review.state === "returned") lines.push(`Returned by ${a.review.by}: ${a.review.note}`);
  if (crop.readOnly) lines.push(`Read only: labelled by ${a.labeler}; only reviewers may edit it.`);
  if (crop.invalid) {
    lines.push(`The stored annotation is invalid, so it is shown unlabelled: ${crop.invalid.join("; ")}`);
    lines.push("Label or reject the crop to replace it (the invalid version is kept in its history).");
  }
  note.replaceChildren(...lines.map((text) => el("div", { text })));
  note.hidden = !lines.length;
}

/** A touch screen has no keys: messages name the toolbar's buttons instead. */
export const coarse = () => matchMedia("(pointer: coarse)").matches;
