// Pre-labels: a model's prediction for the crop on screen, shown as a draft the labeler accepts
// with Enter or Accept, corrects by dragging a point or pressing its number and clicking, or clears
// with Backspace or Clear. Hooked into the label page through its `labeler` interface (api.js).
import { labeler } from "./api.js";
import { api, svgEl } from "../common.js";

const $ = (id) => document.getElementById(id);
const SAME_PX = 0.01;  // a saved point this close to the predicted one was accepted as it was

const D = {
  crop: null,        // the crop the draft belongs to
  prediction: null,  // {model, keypoints, confidence, ...} from GET /api/predictions/<image>
  adopted: false,    // the draft became the page's points (the labeler started correcting)
  seq: 0,
};
window.__prelabel = D;  // for the browser tests

function layer() {
  let svg = $("draft-overlay");
  if (!svg) {
    svg = svgEl("svg", { id: "draft-overlay", class: "draft-overlay", "aria-hidden": "true" });
    $("stage").append(svg);
  }
  return svg;
}

function active() {
  return D.prediction && !D.adopted && labeler.crop === D.crop;
}

function draw() {
  const svg = layer();
  svg.replaceChildren();
  const b = $("draft-badge");
  if (!active()) { svg.hidden = true; b.hidden = true; labeler.showDraft(null); return; }
  const crop = D.crop;
  svg.hidden = false;
  svg.setAttribute("viewBox", `0 0 ${crop.width} ${crop.height}`);
  svg.setAttribute("preserveAspectRatio", "none");
  const px = $("crop").clientWidth / crop.width || 1;  // screen px per image px
  const pts = D.prediction.keypoints;
  const ring = svgEl("g", { class: "draft-points" });
  const path = pts.concat([pts[0]]).map(([x, y], i) => `${i ? "L" : "M"}${x} ${y}`).join(" ");
  ring.append(svgEl("path", { d: path, class: "draft-edge", "vector-effect": "non-scaling-stroke" }));
  pts.forEach(([x, y], i) => {
    const conf = D.prediction.confidence[i];
    const r = (11 + (conf == null ? 0 : (1 - conf) * 8)) / px;  // less sure: a wider ring
    ring.append(svgEl("circle", { cx: x, cy: y, r, class: "draft-ring", "vector-effect": "non-scaling-stroke" }));
    ring.append(svgEl("line", { x1: x - r / 2, y1: y, x2: x + r / 2, y2: y, class: "draft-cross", "vector-effect": "non-scaling-stroke" }));
    ring.append(svgEl("line", { x1: x, y1: y - r / 2, x2: x, y2: y + r / 2, class: "draft-cross", "vector-effect": "non-scaling-stroke" }));
    const t = svgEl("text", { x: x + r * 0.9, y: y - r * 0.7, class: "draft-num", "font-size": 13 / px, "stroke-width": 3 / px });
    t.textContent = String(i + 1);
    ring.append(t);
  });
  svg.append(ring);
  b.hidden = false;
  // A touch screen has no keys: the hint names the buttons beside it (static markup only).
  $("draft-hint").innerHTML = matchMedia("(pointer: coarse)").matches
    ? "Model draft: <b>Accept</b> saves it (checked first) · drag a point to correct it · <b>Clear</b> to place your own"
    : "Model draft · <kbd>Enter</kbd> or <b>Accept</b> saves it · drag or <kbd>1</kbd>–<kbd>6</kbd> to correct · <kbd>Backspace</kbd> or <b>Clear</b> to place your own";
  labeler.showDraft(points());
}

function points() {
  return D.prediction.keypoints.map(([x, y]) => ({ x, y, v: 2 }));
}

// The labeler starts correcting: the draft becomes the page's own points, then the page goes on.
function adopt() {
  if (!active()) return;
  D.adopted = true;
  labeler.setPoints(points());
  draw();
}

// Enter (or Save on the toolbar) on the draft: its points become the labeler's, checked and
// held on a warning exactly as six clicked points are, before any save.
function accept() {
  D.adopted = true;
  labeler.setPoints(points(), { check: false });
  draw();
  labeler.finish();
}

function clear() {
  const wasAdopted = D.adopted;
  D.prediction = null;
  D.adopted = false;
  if (wasAdopted) labeler.setPoints([null, null, null, null, null, null]);
  draw();
  labeler.toast("Draft cleared: click the six points.");
}

async function load(crop) {
  D.crop = crop;
  D.prediction = null;
  D.adopted = false;
  draw();
  if (crop.unreadable || labeler.points.some(Boolean)) return;  // nothing to draw on; an edit or a restored draft: the labeler's points
  const seq = ++D.seq;
  let pred;
  try {
    ({ body: pred } = await api("GET", `/api/predictions/${crop.image}`));
  } catch {
    return;  // unreadable (422): click six points as before
  }
  // No prediction is 204 (not an error); click six points as before.
  if (seq !== D.seq || labeler.crop !== crop || labeler.points.some(Boolean)) return;
  if (!pred || !Array.isArray(pred.keypoints) || pred.keypoints.length !== 6) return;
  D.prediction = pred;
  draw();
}

function onKey(e) {
  if (!active() || e.ctrlKey || e.metaKey || e.altKey) return;
  if (e.target instanceof HTMLInputElement || e.target instanceof HTMLSelectElement) return;
  if (!["help", "name-modal", "conflict"].every((id) => !$(id) || $(id).hidden)) return;
  if (e.key === "Enter") {
    e.preventDefault();
    e.stopImmediatePropagation();
    accept();
  } else if (e.key === "Backspace" || e.key === "Delete") {
    e.preventDefault();
    e.stopImmediatePropagation();
    clear();
  } else if (/^[1-6]$/.test(e.key)) {
    adopt();  // then keys.js selects the point; the next click re-places it
  }
}

// What the saved annotation records: the model, and how far each point moved from its draft.
function beforeSave(body, crop) {
  if (!D.prediction || !D.adopted || crop !== D.crop || body.status !== "labeled") return;
  const corrections = body.keypoints.map(([x, y], i) => {
    if (body.visibility[i] === 0) return null;
    const [px, py] = D.prediction.keypoints[i];
    return Math.round(Math.hypot(x - px, y - py) * 1000) / 1000;
  });
  const moved = corrections.filter((c) => c != null);
  const mean = moved.length ? moved.reduce((a, c) => a + c, 0) / moved.length : 0;
  body.prelabel = {
    model: D.prediction.model,
    accepted: corrections.every((c) => c != null && c < SAME_PX) ? "as_is" : "corrected",
    corrections_px: corrections,
    mean_correction_px: Math.round(mean * 1000) / 1000,
  };
}

/** Hook the draft into the label page. */
export function startDraft() {
  labeler.onCropShown(load);
  labeler.onBeforeSave(beforeSave);
  window.addEventListener("keydown", onKey, true);  // before keys.js's own keys
  // A press on the crop starts a correction: the draft's points are there to be dragged.
  $("stage").addEventListener("pointerdown", (e) => { if (e.button === 0) adopt(); }, true);
  // The toolbar's Save is the touch screen's Enter: on a draft it accepts it (before keys.js).
  $("toolbar").addEventListener("click", (e) => {
    if (!active() || !e.target.closest("#tb-save")) return;
    e.stopPropagation();
    e.target.closest("#tb-save").blur();
    accept();
  }, true);
  for (const [id, fn] of [["draft-accept", accept], ["draft-clear", clear]]) {
    $(id).addEventListener("click", (e) => { e.currentTarget.blur(); if (active()) fn(); });
  }
  new MutationObserver(() => { if (active()) draw(); }).observe($("overlay"), { childList: true });
  new ResizeObserver(() => draw()).observe($("crop"));
}

