// The interface other code on the page hooks into (the model draft, say), and tests may call.
import { S } from "./state.js";
import { render, renderPanel } from "./view.js";
import { toast, showBanner, hideBanner } from "./ui.js";
import { setPoints } from "./edit.js";
import { finish } from "./save.js";

/** The labeling page's state and actions, for modules that add to it. */
export const labeler = {
  /** The crop on screen: {image, url, width, height, color, mode}, or null. */
  get crop() { return S.crop; },
  /** The six points: null (not placed) or {x, y, v} in image pixels. */
  get points() { return S.points.map((p) => (p ? { ...p } : null)); },
  get color() { return S.color; },
  /** Replace the points (undoable) and optionally the colour; nothing is saved.
   *  `check: false` when `finish()` follows, which checks them itself. */
  setPoints,
  /** Select point `i` (0-based): the next click re-places it. */
  select(i) { S.selected = i; render(); },
  /** Redraw the crop, its points and the side panel. */
  draw() { render(); },
  /** List a model draft's six points ({x, y}) in the panel until the labeler's own replace
   *  them; null: none on screen. */
  showDraft(points) {
    if (JSON.stringify(points) === JSON.stringify(S.draftShown)) return;
    S.draftShown = points;
    renderPanel();
  },
  /** Check the geometry and save, or hold the save for Enter on a warning, as the sixth click
   *  does (the points are the labeler's to confirm, wherever they came from). */
  finish() { return finish(); },
  /** Call `fn(crop)` each time a crop is shown (after its draft, if any, is restored). */
  onCropShown(fn) { S.hooks.cropShown.push(fn); },
  /** Call `fn(body, crop)` before a labelled crop's body is queued (it may add fields). */
  onBeforeSave(fn) { S.hooks.beforeSave.push(fn); },
  toast,
  showBanner,
  hideBanner,
};
window.conedataLabeler = labeler;
