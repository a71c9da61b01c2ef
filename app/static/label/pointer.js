// Pointer input on the crop (mouse, pen, fingers): place, drag a point, pan, wheel and pinch zoom.
import { $, S, HIT_PX, TOUCH_HIT_PX, DRAG_PX, TOUCH_DRAG_PX, nextIndex } from "./state.js";
import { hideBanner, toast, coarse } from "./ui.js";
import { layout, render, placeStage, updateInfo, toImage, clampToCrop, zoomAt } from "./view.js";
import { drawLoupe, hideLoupe } from "./loupe.js";
import { place } from "./edit.js";
import { liveCheck, readOnly } from "./save.js";

const touches = new Map();  // pointerId -> {x, y} of each finger on the stage

// The placed point nearest (clientX, clientY) within `radius` screen px, or null.
function hit(clientX, clientY, radius) {
  const r = $("crop").getBoundingClientRect();
  let best = null, bestD = radius;
  S.points.forEach((p, i) => {
    if (!p || p.v === 0) return;
    const sx = r.left + (p.x / S.crop.width) * r.width, sy = r.top + (p.y / S.crop.height) * r.height;
    const d = Math.hypot(sx - clientX, sy - clientY);
    if (d <= bestD) { best = i; bestD = d; }
  });
  return best;
}

function onPointerDown(e) {
  if (!S.crop || e.button !== 0 || !$("conflict").hidden || S.panning || S.pinch) return;
  if (S.rejectMode) hideBanner();  // a click on the crop means points, not a reject
  if (readOnly()) return;
  e.preventDefault();
  const touch = e.pointerType === "touch";
  const grabbed = S.selected == null ? hit(e.clientX, e.clientY, touch ? TOUCH_HIT_PX : HIT_PX) : null;
  if (grabbed != null) {
    // A press on a placed point drags it; released where it was pressed, it is a click.
    S.drag = { i: grabbed, moved: false, start: JSON.stringify(S.points), x: e.clientX, y: e.clientY, shift: e.shiftKey, touch };
    $("overlay").setPointerCapture(e.pointerId);
    $("stage").classList.add("dragging");
    if (touch) drawLoupe(e.clientX, e.clientY);
    return;
  }
  if (touch) {
    // A finger hides what it touches: the loupe shows the spot, the point goes where it lifts.
    S.press = { x: e.clientX, y: e.clientY };
    $("overlay").setPointerCapture(e.pointerId);
    drawLoupe(e.clientX, e.clientY);
    return;
  }
  clickAt(e.clientX, e.clientY, e.shiftKey);
}

function clickAt(clientX, clientY, shift) {
  const i = nextIndex();
  if (i == null) {
    toast(coarse() ? "All six points are set: drag one to move it, or Save."
      : "All six points are set: drag one to move it, press 1–6 to re-place one, or Enter to save.");
    return;
  }
  const p = toImage(clientX, clientY);
  place(i, p.x, p.y, shift ? 1 : 2);
}

function onPointerMove(e) {
  const touch = e.pointerType === "touch";
  if (!touch) S.mouse = { x: e.clientX, y: e.clientY, over: true };
  if (!S.crop || S.panning || S.pinch) return;
  if (S.press) {
    S.press = { x: e.clientX, y: e.clientY };
    drawLoupe(e.clientX, e.clientY);
    return;
  }
  if (!touch || S.drag) drawLoupe(e.clientX, e.clientY);
  if (!S.drag) return;
  const still = S.drag.touch ? TOUCH_DRAG_PX : DRAG_PX;
  if (!S.drag.moved && Math.hypot(e.clientX - S.drag.x, e.clientY - S.drag.y) < still) return;
  const p = clampToCrop(toImage(e.clientX, e.clientY));
  const q = S.points[S.drag.i];
  S.drag.moved = true;
  S.points[S.drag.i] = { ...q, x: p.x, y: p.y };
  render();
}

function onPointerUp(e) {
  if (e.pointerType === "touch") hideLoupe();
  if (S.press) {
    const at = S.press;
    S.press = null;
    if (e.type === "pointerup") clickAt(at.x, at.y, false);
    return;
  }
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

// --- two fingers: pinch zooms about them, and moving them together pans --------------------------

function fingers() {
  const [a, b] = [...touches.values()];
  return { d: Math.hypot(a.x - b.x, a.y - b.y) || 1, m: { x: (a.x + b.x) / 2, y: (a.y + b.y) / 2 } };
}

function onTouchDown(e) {
  if (e.pointerType !== "touch" || !S.crop || S.crop.unreadable) return;
  touches.set(e.pointerId, { x: e.clientX, y: e.clientY });
  if (touches.size !== 2) return;
  e.stopImmediatePropagation();  // the second finger places, pans and corrects nothing
  if (S.panning) { S.panning = null; $("stage-wrap").classList.remove("panning"); }
  // The first finger's pending point or drag is not what was meant.
  if (S.drag) { S.points = JSON.parse(S.drag.start); S.drag = null; $("stage").classList.remove("dragging"); render(); }
  S.press = null;
  hideLoupe();
  const { d, m } = fingers();
  S.pinch = { d0: d, z0: S.scale, img: toImage(m.x, m.y) };
}

function onTouchMove(e) {
  if (!touches.has(e.pointerId)) return;
  touches.set(e.pointerId, { x: e.clientX, y: e.clientY });
  if (!S.pinch || touches.size < 2) return;
  e.stopPropagation();
  const { d, m } = fingers();
  const z = Math.min(Math.max(S.pinch.z0 * d / S.pinch.d0, 0.5), 80);
  const wrap = $("stage-wrap").getBoundingClientRect();
  S.zoom = z;
  S.pan = { x: m.x - wrap.left - S.pinch.img.x * z, y: m.y - wrap.top - S.pinch.img.y * z };
  layout();
  render();
}

function onTouchUp(e) {
  if (!touches.delete(e.pointerId)) return;
  if (S.pinch) {
    e.stopPropagation();  // the finger left last places nothing either
    if (!touches.size) S.pinch = null;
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
  overlay.addEventListener("pointerleave", (e) => { if (e.pointerType !== "touch") { hideLoupe(); S.mouse.over = false; } });
  const wrap = $("stage-wrap");
  wrap.addEventListener("wheel", (e) => { if (S.crop) { e.preventDefault(); zoomAt(e.deltaY < 0 ? 1.25 : 0.8, e.clientX, e.clientY); } }, { passive: false });
  // Capture: fingers are counted, and panning starts, before the overlay places a point.
  wrap.addEventListener("pointerdown", onTouchDown, true);
  wrap.addEventListener("pointermove", onTouchMove, true);
  wrap.addEventListener("pointerup", onTouchUp, true);
  wrap.addEventListener("pointercancel", onTouchUp, true);
  wrap.addEventListener("pointerdown", onPanStart, true);
  wrap.addEventListener("pointermove", onPanMove);
  wrap.addEventListener("pointerup", onPanEnd);
  wrap.addEventListener("pointercancel", onPanEnd);
  wrap.addEventListener("auxclick", (e) => e.preventDefault());
  // Messages below the crop come and go: a fitted crop refits to the room left.
  new ResizeObserver(() => { if (S.crop && !S.zoom && !S.drag && !S.press) { layout(); render(); } }).observe(wrap);
}
