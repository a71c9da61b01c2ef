// The label page's one shared state, its constants and the undo history of the points.
export const $ = (id) => document.getElementById(id);
export const AHEAD = 2;               // crops claimed and preloaded ahead, so a dead network does not stop work
export const OUTBOX_KEY = "conedata.outbox.v1";
export const NUDGE = 0.25;            // arrow keys move the selected point by this many image pixels
export const HIT_PX = 8;              // grab a placed point within this many screen pixels
export const TOUCH_HIT_PX = 22;       // ... with a finger (the platforms' 44-48 px target, halved)
export const DRAG_PX = 3;             // a press on a point that moves less than this is a click
export const TOUCH_DRAG_PX = 8;       // ... a finger's press, which trembles more
export const RECENT = 20;             // Back walks this many of the labeler's own last saves
export const CONFIRM_CODES = new Set(["left_right_swap", "outside_crop", "vertical_order", "points_too_close"]);
export const RENEW_MS = 4 * 60 * 1000;

export const S = {
  tpl: null,
  me: null,
  role: null,
  crop: null,          // {image, url, width, height, color, etag, mode: "queue"|"edit"}
  points: [null, null, null, null, null, null],
  selected: null,      // index chosen with 1-6: the next click re-places it
  lastTouched: null,
  color: "unknown_cone",
  history: [],
  future: [],
  warnings: [],
  confirm: null,       // pending warning confirmation
  rejectMode: false,
  queue: [],           // claimed crops waiting, preloaded
  filling: false,
  exhausted: false,
  zoom: null,          // null = fit; every crop opens fitted
  scale: 1,
  pan: { x: 0, y: 0 }, // where the crop's top-left corner sits in the stage area (CSS px)
  panning: null,       // {x, y, px, py} while dragging the view (space+drag or middle button)
  spaceDown: false,
  panMode: false,      // the toolbar's Pan: a drag (a finger) moves the view instead of placing
  mouse: { x: 0, y: 0, over: false },  // the pointer's last position, for the loupe
  drafts: {},          // image -> {points, color, history}: points placed on a crop left unsaved
  skipped: [],         // images skipped this session: never asked for again
  returnTo: null,      // the review page this edit came from, to go back after the save
  hooks: { cropShown: [], beforeSave: [] },
  refused: new Set(),  // images whose last save the server refused (not a conflict, not offline)
  loupe: true,
  drag: null,
  press: null,         // {x, y}: a finger down away from any point; the point goes where it lifts
  pinch: null,         // two fingers down: {d0, z0, img} (the image point under their midpoint)
  recent: [],          // the images this labeler saved last, oldest first (at most RECENT)
  walk: null,          // index into recent of the crop Back shows, or null at the queue
  draftShown: null,    // a model draft's six points, listed in the panel until it is accepted
  shownAt: 0,
  lastSaved: null,
  etags: {},           // image -> ETag after our last successful save
  outbox: [],
  flushing: false,
  retryMs: 1000,
  retryTimer: null,
  geomSeq: 0,
  checking: null,      // the crop whose geometry check decides its save (six points, a draft)
};
window.__labeler = S;  // for the browser tests and for curious labelers

/** The point the next click places: the selected one, else the first not yet set. */
export function nextIndex() {
  if (S.selected != null) return S.selected;
  const i = S.points.findIndex((p) => p === null);
  return i === -1 ? null : i;
}

export const complete = () => S.points.every(Boolean);

/** Remember the points before a change, for undo. */
export function snapshot() {
  S.history.push(JSON.stringify(S.points));
  if (S.history.length > 200) S.history.shift();
  S.future = [];
}

/** Step the points back (undo) or forward (redo); false when there is nothing to step to. */
export function stepBack() {
  if (!S.history.length) return false;
  S.future.push(JSON.stringify(S.points));
  S.points = JSON.parse(S.history.pop());
  return true;
}

export function stepForward() {
  if (!S.future.length) return false;
  S.history.push(JSON.stringify(S.points));
  S.points = JSON.parse(S.future.pop());
  return true;
}
