// Pointer input on the crop (mouse, pen, a finger): place, drag a point, pan the view, wheel zoom.
import { $, S, HIT_PX, DRAG_PX, nextIndex } from "./state.js";
import { hideBanner, toast } from "./ui.js";
import { render, placeStage, updateInfo, toImage, clampToCrop, zoomAt } from "./view.js";
import { drawLoupe, hideLoupe } from "./loupe.js";
import { place } from "./edit.js";
import { liveCheck, readOnly } from "./save.js";

function hit(clientX, clientY) {
  const r = $("crop").getBoundingClientRect();
  let best = null, bestD = HIT_PX;
  S.points.forEach((p, i) => {
    if (!p || p.v === 0) return;
    const sx = r.left + (p.x / S.crop.width) * r.width, sy = r.top + (p.y / S.crop.height) * r.height;
    const d = Math.hypot(sx - clientX, sy - clientY);
    if (d <= bestD) { best = i; bestD = d; }
  });
  return best;
}

function onPointerDown(e) {
  if (!S.crop || e.button !== 0 || !$("conflict").hidden || S.panning) return;
  if (S.rejectMode) hideBanner();  // a click on the crop means points, not a reject
  if (readOnly()) return;
  e.preventDefault();
  const grabbed = S.selected == null ? hit(e.clientX, e.clientY) : null;
  if (grabbed != null) {
    // A press on a placed point drags it; released where it was pressed, it is a click.
    S.drag = { i: grabbed, moved: false, start: JSON.stringify(S.points), x: e.clientX, y: e.clientY, shift: e.shiftKey };
    $("overlay").setPointerCapture(e.pointerId);
    $("stage").classList.add("dragging");
    return;
  }
  clickAt(e.clientX, e.clientY, e.shiftKey);
}

function clickAt(clientX, clientY, shift) {
  const i = nextIndex();
  if (i == null) {
    toast("All six points are set: drag one to move it, press 1–6 to re-place one, or Enter to save.");
    return;
  }
  const p = toImage(clientX, clientY);
  place(i, p.x, p.y, shift ? 1 : 2);
}

function onPointerMove(e) {
  S.mouse = { x: e.clientX, y: e.clientY, over: true };
  if (!S.crop || S.panning) return;
  drawLoupe(e.clientX, e.clientY);
  if (!S.drag) return;
  if (!S.drag.moved && Math.hypot(e.clientX - S.drag.x, e.clientY - S.drag.y) < DRAG_PX) return;
  const p = clampToCrop(toImage(e.clientX, e.clientY));
  const q = S.points[S.drag.i];
  S.drag.moved = true;
  S.points[S.drag.i] = { ...q, x: p.x, y: p.y };
  render();
}

function onPointerUp() {
  if (!S.drag) return;
  const drag = S.drag;
  S.drag = null;
  $("stage").classList.remove("dragging");
  if (drag.moved) {
    S.history.push(drag.start);
    S.future = [];
    S.lastTouched = drag.i;
    liveCheck();
  } else {
    clickAt(drag.x, drag.y, drag.shift);  // a click near a placed point places the next one
  }
}

// --- pan ----------------------------------------------------------------------------------------

function onPanStart(e) {
  if (!S.crop || !(e.button === 1 || (e.button === 0 && (S.spaceDown || S.panMode)))) return;
  e.preventDefault();
  e.stopPropagation();
  if (!S.zoom) S.zoom = S.scale;  // a panned view is no longer "fit"
  S.panning = { x: e.clientX, y: e.clientY, px: S.pan.x, py: S.pan.y };
  $("stage-wrap").setPointerCapture(e.pointerId);
  $("stage-wrap").classList.add("panning");
  hideLoupe();
}

function onPanMove(e) {
  if (!S.panning) return;
  S.pan = { x: S.panning.px + e.clientX - S.panning.x, y: S.panning.py + e.clientY - S.panning.y };
  placeStage();
}

function onPanEnd() {
  if (!S.panning) return;
  S.panning = null;
  $("stage-wrap").classList.remove("panning");
  updateInfo();
}

/** Listen to the crop's pointer events. */
export function attachPointer() {
  const overlay = $("overlay");
  overlay.addEventListener("pointerdown", onPointerDown);
  overlay.addEventListener("pointermove", onPointerMove);
  overlay.addEventListener("pointerup", onPointerUp);
  overlay.addEventListener("pointercancel", onPointerUp);
  overlay.addEventListener("pointerleave", () => { hideLoupe(); S.mouse.over = false; });
  const wrap = $("stage-wrap");
  wrap.addEventListener("wheel", (e) => { if (S.crop) { e.preventDefault(); zoomAt(e.deltaY < 0 ? 1.25 : 0.8, e.clientX, e.clientY); } }, { passive: false });
  wrap.addEventListener("pointerdown", onPanStart, true);  // before the overlay places a point
  wrap.addEventListener("pointermove", onPanMove);
  wrap.addEventListener("pointerup", onPanEnd);
  wrap.addEventListener("pointercancel", onPanEnd);
  wrap.addEventListener("auxclick", (e) => e.preventDefault());
}
