// Changes to the points (place, undo, redo, nudge, colour), each redrawn and re-checked.
import { S, nextIndex, snapshot, stepBack, stepForward, complete } from "./state.js";
import { hideBanner } from "./ui.js";
import { render, clampToCrop } from "./view.js";
import { finish, liveCheck, readOnly } from "./save.js";

export function place(i, x, y, v) {
  const wasComplete = complete();
  snapshot();
  S.points[i] = { x, y, v };
  S.lastTouched = i;
  S.selected = null;
  S.confirm = null;
  hideBanner();
  render();
  if (complete()) {
    if (!wasComplete) finish();          // the sixth point: check, then save and advance
    else liveCheck();
  }
}

/** The highlighted point is not in the crop (v=0). */
export function notInCrop() {
  const i = nextIndex();
  if (i != null) place(i, 0, 0, 0);
}

/** Replace all six points (undoable) and optionally the colour; nothing is saved. */
export function setPoints(points, { color = null, check = true } = {}) {
  snapshot();
  S.points = points.map((p) => (p ? { x: p.x, y: p.y, v: p.v ?? 2 } : null));
  if (color) S.color = color;
  S.selected = null;
  S.confirm = null;
  hideBanner();
  render();
  if (check && complete()) liveCheck();
}

export function setColor(color) {
  S.color = color;
  render();
  if (complete()) liveCheck();
}

export function undo() {
  if (!stepBack()) return;
  S.confirm = null;
  S.warnings = [];
  hideBanner();
  render();
  if (complete()) liveCheck();
}

export function redo() {
  if (!stepForward()) return;
  render();
  if (complete()) liveCheck();
}

export function nudge(dx, dy) {
  if (readOnly()) return;
  const i = S.selected ?? S.lastTouched;
  if (i == null || !S.points[i] || S.points[i].v === 0) return;
  snapshot();
  const p = S.points[i];
  S.points[i] = { ...p, ...clampToCrop({ x: p.x + dx, y: p.y + dy }) };
  render();
  if (complete()) liveCheck();
}
