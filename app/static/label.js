// The labeling page: six clicks per cone, keyboard for everything else, an outbox for saves.
import {
  api, getSession, setCsrf, HttpError, el, svgEl, drawCone, pointsOf, warnSets, prettyName, CONE_COLORS,
} from "./common.js";

const $ = (id) => document.getElementById(id);
const AHEAD = 2;               // crops claimed and preloaded ahead, so a dead network does not stop work
const OUTBOX_KEY = "conedata.outbox.v1";
const NUDGE = 0.25;            // arrow keys move the selected point by this many image pixels
const HIT_PX = 8;              // grab a placed point within this many screen pixels
const DRAG_PX = 3;             // a press on a point that moves less than this is a click
const CONFIRM_CODES = new Set(["left_right_swap", "outside_crop", "vertical_order", "points_too_close"]);
const RENEW_MS = 4 * 60 * 1000;

const S = {
  tpl: null,
  me: null,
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

// --- outbox: saves survive a dead network, a 503 and a reload -----------------------------------

function loadOutbox() {
  try { S.outbox = JSON.parse(localStorage.getItem(OUTBOX_KEY) || "[]"); } catch { S.outbox = []; }
}
function saveOutbox() {
  localStorage.setItem(OUTBOX_KEY, JSON.stringify(S.outbox));
  const n = S.outbox.length;
  $("pending").hidden = n === 0;
  $("pending").textContent = `${n} pending`;
}

function enqueue(image, body, seconds) {
  const waiting = S.outbox.find((it) => it.image === image && !it.sending);
  if (waiting) {
    waiting.body = body;      // not sent yet: the newer version replaces it, same precondition
    waiting.seconds = seconds;
  } else {
    const known = S.crop && S.crop.image === image ? S.crop.etag : S.etags[image];
    const inflight = S.outbox.some((it) => it.image === image);
    S.outbox.push({
      id: `${Date.now()}-${Math.random().toString(36).slice(2)}`, image, body, seconds,
      // Behind an unsent save of the same crop: use whatever ETag that save gets.
      mode: known || inflight ? "update" : "create", etag: inflight ? null : known || null,
    });
  }
  saveOutbox();
  flush();
}

function scheduleRetry() {
  clearTimeout(S.retryTimer);
  S.retryTimer = setTimeout(flush, S.retryMs);
  S.retryMs = Math.min(S.retryMs * 2, 8000);
}

async function flush() {
  if (S.flushing) return;
  S.flushing = true;
  try {
    while (S.outbox.length) {
      const item = S.outbox[0];
      item.sending = true;
      const etag = item.mode === "update" ? item.etag || S.etags[item.image] : null;
      const headers = etag ? { "If-Match": `"${etag}"` } : { "If-None-Match": "*" };
      if (item.seconds != null) headers["X-Labeling-Seconds"] = String(item.seconds);
      let done = false;
      try {
        const r = await api("PUT", `/api/annotations/${item.image}`, { json: item.body, headers });
        S.etags[item.image] = r.body.etag;
        if (S.crop && S.crop.image === item.image) S.crop.etag = r.body.etag;
        if (S.lastSaved && S.lastSaved.image === item.image) S.lastSaved.etag = r.body.etag;
        done = true;
        setOffline(false);
      } catch (e) {
        item.sending = false;
        if (e instanceof TypeError || (e instanceof HttpError && [502, 503, 504].includes(e.status))) {
          setOffline(true);
          saveOutbox();
          scheduleRetry();
          return;
        }
        if (e.status === 403 && /CSRF/.test(e.message)) {
          await getSession().catch(() => {});
          if (!item.csrfRetried) { item.csrfRetried = true; continue; }
        }
        if (e.status === 401) {
          toast("Your session ended: log in again; your saves are kept.", "error");
          saveOutbox();
          setTimeout(sessionEnded, 1500);
          return;
        }
        if (e.status === 412) {
          const choice = await resolveConflict(item, e.body || {});
          if (choice === "mine") {
            item.mode = e.body && e.body.etag ? "update" : "create";
            item.etag = (e.body && e.body.etag) || null;
            saveOutbox();
            continue;
          }
          done = true;
          if (e.body && e.body.etag) S.etags[item.image] = e.body.etag;
        } else {
          const details = e.body && e.body.details ? `: ${[].concat(e.body.details).join("; ")}` : "";
          toast(`Not saved ${item.image.split("/").pop()}: ${e.message}${details}`, "error");
          S.refused.add(item.image);
          done = true;
        }
      }
      if (done) {
        S.outbox.shift();
        // A save queued behind this one for the same crop now knows its ETag.
        for (const it of S.outbox) if (it.image === item.image && it.mode === "update" && !it.etag) it.etag = S.etags[item.image];
        S.retryMs = 1000;
        saveOutbox();
      }
    }
  } finally {
    S.flushing = false;
  }
}

// Logged out (expired session, user removed, server restarted with another key): the outbox
// stays in localStorage and is sent after the next login.
function sessionEnded() {
  if (document.body.dataset.noAuth === "1") { location.reload(); return; }
  location.href = `/login?next=${encodeURIComponent(location.pathname + location.search)}`;
}

function setOffline(off) {
  $("offline").hidden = !off;
}

// --- the conflict dialog ----------------------------------------------------------------------

function thumb(container, url, width, height, points) {
  container.replaceChildren();
  const s = Math.max(1, Math.floor(Math.min(300 / width, 300 / height)));
  const img = el("img", { src: url, width: width * s, height: height * s, alt: "" });
  const svg = svgEl("svg", { viewBox: `0 0 ${width} ${height}`, preserveAspectRatio: "none" });
  drawCone(svg, S.tpl, points, { px: s, radius: 3.5 });
  container.append(img, svg);
}

function resolveConflict(item, body) {
  return new Promise((resolve) => {
    const theirs = body.current;
    const crop = S.crop && S.crop.image === item.image ? S.crop : S.lastSaved && S.lastSaved.image === item.image ? S.lastSaved : null;
    const url = `/api/images/${item.image}`;
    const w = crop ? crop.width : (theirs && theirs.width) || 64;
    const h = crop ? crop.height : (theirs && theirs.height) || 64;
    $("conflict-text").textContent = theirs
      ? `${item.image.split("/").pop()} was saved by ${theirs.labeler || "someone"} (revision ${theirs.revision}, ${theirs.status}${theirs.status === "rejected" ? `: ${prettyName(theirs.reject_reason)}` : ""}) after you opened it.`
      : `${item.image.split("/").pop()} changed on the server after you opened it.`;
    thumb($("conflict-mine"), url, w, h, item.body.status === "labeled" ? pointsOf(item.body) : pointsOf(null));
    thumb($("conflict-theirs"), url, w, h, theirs && theirs.status === "labeled" ? pointsOf(theirs) : pointsOf(null));
    $("conflict-theirs-cap").textContent = theirs ? `Theirs (${theirs.labeler || "?"})` : "Theirs";
    $("conflict").hidden = false;
    const finish = (choice) => {
      $("conflict").hidden = true;
      document.removeEventListener("keydown", onKey, true);
      if (choice === "theirs" && S.crop && S.crop.image === item.image && theirs) {
        S.crop.etag = body.etag;
        S.points = pointsOf(theirs);
        render();
      }
      resolve(choice);
    };
    const onKey = (e) => {
      if (e.key === "k" || e.key === "K") { e.preventDefault(); e.stopPropagation(); finish("mine"); }
      if (e.key === "t" || e.key === "T") { e.preventDefault(); e.stopPropagation(); finish("theirs"); }
    };
    document.addEventListener("keydown", onKey, true);
    $("keep-mine").onclick = () => finish("mine");
    $("take-theirs").onclick = () => finish("theirs");
  });
}

// --- the crop queue ----------------------------------------------------------------------------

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

async function fill() {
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

async function nextCrop() {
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

async function show(crop, { points = null, color = null } = {}) {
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

async function renewClaim() {
  if (!S.crop || S.crop.mode !== "queue") return;
  try {
    const r = await api("PUT", `/api/claims/${S.crop.image}`);
    S.crop.claim_expires_at = r.body.claim_expires_at;
  } catch (e) {
    if (e.status === 409) toast("Your claim on this crop ran out and someone else took it; skipping.", "error"), nextCrop();
  }
}
setInterval(() => { if (document.visibilityState === "visible") renewClaim(); }, RENEW_MS);

// `mine`: the labeler's own labeling of it (Back), wherever the server keeps it, not the crop's.
async function openForEdit(image, { mine = false } = {}) {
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

// --- layout and drawing ----------------------------------------------------------------------

function fitScale() {
  const wrap = $("stage-wrap");
  const margin = wrap.clientWidth < 600 ? 8 : 48;  // on a phone the crop fills the width
  const fit = Math.min((wrap.clientWidth - margin) / S.crop.width, (wrap.clientHeight - margin) / S.crop.height);
  return fit >= 2 ? Math.floor(fit) : Math.max(fit, 0.25);
}

function layout() {
  if (!S.crop) return;
  S.scale = S.zoom || fitScale();
  const img = $("crop");
  img.style.width = `${S.crop.width * S.scale}px`;
  img.style.height = `${S.crop.height * S.scale}px`;
  if (!S.zoom) {
    const wrap = $("stage-wrap");
    S.pan = { x: (wrap.clientWidth - S.crop.width * S.scale) / 2, y: (wrap.clientHeight - S.crop.height * S.scale) / 2 };
  }
  placeStage();
  const svg = $("overlay");
  svg.setAttribute("viewBox", `0 0 ${S.crop.width} ${S.crop.height}`);
  svg.setAttribute("preserveAspectRatio", "none");
  updateInfo();
}

function placeStage() {
  const st = $("stage");
  st.style.left = `${Math.round(S.pan.x)}px`;
  st.style.top = `${Math.round(S.pan.y)}px`;
}

function nextIndex() {
  if (S.selected != null) return S.selected;
  const i = S.points.findIndex((p) => p === null);
  return i === -1 ? null : i;
}

function render() {
  if (!S.crop) return;
  const svg = $("overlay");
  svg.replaceChildren();
  if (S.scale >= 14) {
    // A faint pixel grid at high zoom: every pixel edge is a whole coordinate.
    const g = svgEl("g", { class: "grid", stroke: "rgba(255,255,255,0.07)", "stroke-width": 1, "vector-effect": "non-scaling-stroke" });
    for (let x = 1; x < S.crop.width; x++) g.append(svgEl("line", { x1: x, y1: 0, x2: x, y2: S.crop.height, "vector-effect": "non-scaling-stroke" }));
    for (let y = 1; y < S.crop.height; y++) g.append(svgEl("line", { x1: 0, y1: y, x2: S.crop.width, y2: y, "vector-effect": "non-scaling-stroke" }));
    svg.append(g);
  }
  const { warned, warnedEdges } = warnSets(S.warnings);
  drawCone(svg, S.tpl, S.points, { px: S.scale, warned, warnedEdges, selected: S.selected, radius: 6 });
  renderSide(warned);
}

function renderSide(warned) {
  const next = nextIndex();
  const list = $("points");
  list.replaceChildren();
  S.tpl.keypoints.forEach((name, i) => {
    const p = S.points[i];
    const state = !p ? "" : p.v === 0 ? "not in crop" : p.v === 1 ? "occluded" : `${p.x.toFixed(2)}, ${p.y.toFixed(2)}`;
    const li = el("li", { class: [p ? "placed" : "", i === next ? "next" : "", warned.has(i) ? "warn" : ""].join(" ") },
      el("span", { class: "sw" }), el("span", { text: `${i + 1} ${prettyName(name)}` }), el("span", { class: "st", text: state }));
    li.firstChild.style.background = S.tpl.keypoint_colors[i];
    list.append(li);
  });
  drawDiagram(next, warned);
  const chip = $("color");
  chip.textContent = prettyName(S.color);
  chip.style.setProperty("--chip", CONE_COLORS[S.color] || "#888");
  const pick = $("tb-color");
  if (pick.value !== S.color) pick.value = S.color;
  $("rule").classList.toggle("active", S.color === "large_orange_cone");
  $("warnings").replaceChildren(...S.warnings.map((w) => el("div", { text: w.message })));
}

// Where the six points sit on a schematic cone (left side up, right side down).
const DIAGRAM = [[22, 138], [38, 96], [48, 62], [72, 62], [82, 96], [98, 138]];

function drawDiagram(next, warned) {
  const svg = $("diagram");
  svg.replaceChildren();
  svg.append(svgEl("path", { d: "M60 8 L16 140 L104 140 Z", fill: "#2a2f36", stroke: "#4a515b", "stroke-width": 1.5 }));
  svg.append(svgEl("path", { d: "M38 96 L48 62 L72 62 L82 96 Z", fill: "#3c434c" }));
  svg.append(svgEl("rect", { x: 8, y: 138, width: 104, height: 6, rx: 2, fill: "#3c434c" }));
  DIAGRAM.forEach(([x, y], i) => {
    const p = S.points[i];
    if (i === next) svg.append(svgEl("circle", { cx: x, cy: y, r: 11, fill: "none", stroke: "#ff8a1f", "stroke-width": 2.5, class: "next-ring" }));
    svg.append(svgEl("circle", {
      cx: x, cy: y, r: 6.5, fill: p ? (p.v === 2 ? S.tpl.keypoint_colors[i] : "#111") : "#15181c",
      stroke: warned.has(i) ? "#ff3b3b" : S.tpl.keypoint_colors[i], "stroke-width": 2,
    }));
    const t = svgEl("text", { x, y: y + 3.5, "text-anchor": "middle", "font-size": 9, "font-weight": 700, fill: p && p.v === 2 ? "#000" : "#ddd" });
    t.textContent = p && p.v === 0 ? "×" : String(i + 1);
    svg.append(t);
  });
}

function updateInfo() {
  const c = S.crop;
  $("crop-name").textContent = c ? c.image.split("/").pop() : "–";
  $("crop-size").textContent = c ? `${c.width} × ${c.height} px` : "–";
  $("zoom").textContent = c ? `${Math.round(S.scale * 100)} %${S.zoom ? "" : " (fit)"}` : "–";
  $("queue-info").textContent = c && c.mode === "edit" ? "editing" : `${S.queue.length} ahead`;
}

// --- the loupe --------------------------------------------------------------------------------

function drawLoupe(clientX, clientY) {
  const loupe = $("loupe");
  if (!S.loupe || !S.crop || !$("crop").complete) { loupe.hidden = true; return; }
  const p = toImage(clientX, clientY);
  const size = 180;
  const dpr = window.devicePixelRatio || 1;
  if (loupe.width !== size * dpr) { loupe.width = size * dpr; loupe.height = size * dpr; }
  const mag = Math.min(Math.max(S.scale * 3, 12), 64);   // screen px per image px in the loupe
  const ctx = loupe.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.imageSmoothingEnabled = false;
  ctx.fillStyle = "#000";
  ctx.fillRect(0, 0, size, size);
  const half = size / 2 / mag;
  ctx.save();
  ctx.translate(size / 2 - p.x * mag, size / 2 - p.y * mag);
  ctx.scale(mag, mag);
  ctx.drawImage($("crop"), 0, 0, S.crop.width, S.crop.height);
  ctx.restore();
  const toL = (q) => [(q.x - p.x) * mag + size / 2, (q.y - p.y) * mag + size / 2];
  ctx.lineWidth = 1.5;
  for (const [a, b] of S.tpl.skeleton) {
    const pa = S.points[a], pb = S.points[b];
    if (!pa || !pb || !pa.v || !pb.v) continue;
    ctx.strokeStyle = "rgba(255,255,255,0.8)";
    ctx.beginPath(); ctx.moveTo(...toL(pa)); ctx.lineTo(...toL(pb)); ctx.stroke();
  }
  S.points.forEach((q, i) => {
    if (!q || !q.v) return;
    const [x, y] = toL(q);
    ctx.fillStyle = S.tpl.keypoint_colors[i];
    ctx.beginPath(); ctx.arc(x, y, 4, 0, Math.PI * 2); ctx.fill();
  });
  ctx.strokeStyle = "rgba(255,138,31,0.95)";
  ctx.lineWidth = 1;
  ctx.beginPath();
  ctx.moveTo(size / 2, 0); ctx.lineTo(size / 2, size / 2 - 6);
  ctx.moveTo(size / 2, size / 2 + 6); ctx.lineTo(size / 2, size);
  ctx.moveTo(0, size / 2); ctx.lineTo(size / 2 - 6, size / 2);
  ctx.moveTo(size / 2 + 6, size / 2); ctx.lineTo(size, size / 2);
  ctx.stroke();
  void half;
  const off = 28;
  let left = clientX + off, top = clientY - size - off;
  if (left + size > window.innerWidth) left = clientX - size - off;
  if (top < 0) top = clientY + off;
  loupe.style.left = `${left}px`;
  loupe.style.top = `${top}px`;
  loupe.hidden = false;
}

// --- pointer input ---------------------------------------------------------------------------

// Continuous image coordinates: (0, 0) is the top-left corner of the top-left pixel.
function toImage(clientX, clientY) {
  const r = $("crop").getBoundingClientRect();
  return { x: ((clientX - r.left) / r.width) * S.crop.width, y: ((clientY - r.top) / r.height) * S.crop.height };
}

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

function snapshot() {
  S.history.push(JSON.stringify(S.points));
  if (S.history.length > 200) S.history.shift();
  S.future = [];
}

function place(i, x, y, v) {
  const wasComplete = S.points.every(Boolean);
  snapshot();
  S.points[i] = { x, y, v };
  S.lastTouched = i;
  S.selected = null;
  S.confirm = null;
  hideBanner();
  render();
  if (S.points.every(Boolean)) {
    if (!wasComplete) finish();          // the sixth point: check, then save and advance
    else liveCheck();
  }
}

function readOnly() {
  if (!S.crop || !S.crop.readOnly) return false;
  toast(`Read only: ${S.crop.annotation.labeler} labelled this crop; only reviewers may edit it.`, "error");
  return true;
}

function showNote(crop) {
  const note = $("review-note");
  const a = crop.annotation;
  const lines = [];
  if (a && a.review && a.review.state === "returned") lines.push(`Returned by ${a.review.by}: ${a.review.note}`);
  if (crop.readOnly) lines.push(`Read only: labelled by ${a.labeler}; only reviewers may edit it.`);
  note.replaceChildren(...lines.map((text) => el("div", { text })));
  note.hidden = !lines.length;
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

function clampToCrop(p) {
  return { x: Math.min(Math.max(p.x, 0), S.crop.width), y: Math.min(Math.max(p.y, 0), S.crop.height) };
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

// --- zoom and pan ---------------------------------------------------------------------------

// Zoom by `f` keeping the image point under (clientX, clientY) where it is on screen.
function zoomAt(f, clientX, clientY) {
  if (!S.crop) return;
  const before = toImage(clientX, clientY);
  let z = S.scale * f;
  if (z >= 2) z = f > 1 ? Math.max(Math.round(z), Math.floor(S.scale) + 1) : Math.min(Math.round(z), Math.ceil(S.scale) - 1);
  z = Math.min(Math.max(z, 0.5), 80);
  const wrap = $("stage-wrap").getBoundingClientRect();
  S.zoom = z;
  S.pan = { x: clientX - wrap.left - before.x * z, y: clientY - wrap.top - before.y * z };
  layout();
  render();
  if (S.mouse.over) drawLoupe(S.mouse.x, S.mouse.y);
}

function zoomBy(f) {
  const r = $("stage-wrap").getBoundingClientRect();
  zoomAt(f, r.left + r.width / 2, r.top + r.height / 2);
}

function refit() {
  S.zoom = null;
  layout();
  render();
}

function onPanStart(e) {
  if (!S.crop || !(e.button === 1 || (e.button === 0 && (S.spaceDown || S.panMode)))) return;
  e.preventDefault();
  e.stopPropagation();
  if (!S.zoom) S.zoom = S.scale;  // a panned view is no longer "fit"
  S.panning = { x: e.clientX, y: e.clientY, px: S.pan.x, py: S.pan.y };
  $("stage-wrap").setPointerCapture(e.pointerId);
  $("stage-wrap").classList.add("panning");
  $("loupe").hidden = true;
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

// --- geometry warnings -------------------------------------------------------------------------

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

async function liveCheck() {
  await checkGeometry();
  render();
}

// Six points set at once (the sixth click, a model draft accepted): check, then save unless a
// warning holds the save. Until the check answers, Enter waits for it instead of saving.
async function finish() {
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
      // A touch screen has no keys: name the toolbar's buttons instead.
      matchMedia("(pointer: coarse)").matches ? "<b>Save</b> save as is · <b>Undo</b> undo · drag a point to fix"
        : swap ? "<kbd>F</kbd> flip left/right and save · <kbd>Enter</kbd> save as is · <kbd>Z</kbd> undo · drag to fix"
          : "<kbd>Enter</kbd> save as is · <kbd>Z</kbd> undo · drag or <kbd>1</kbd>–<kbd>6</kbd> to fix",
      serious,
    );
    return;
  }
  save();
}

function whyNotSave() {
  const n = S.points.filter(Boolean).length;
  const i = nextIndex();
  const next = i == null ? "" : `; next is ${i + 1} ${prettyName(S.tpl.keypoints[i])}`;
  toast(`Not saved: ${n} of 6 points placed${next}. Press X for a point not in the crop, or R to reject the crop.`, "error");
}

function flipLeftRight() {
  snapshot();
  S.points = S.tpl.flip_idx.map((j) => S.points[j]);
  S.confirm = null;
  hideBanner();
  render();
}

// --- saving, rejecting, skipping -------------------------------------------------------------

function elapsed() {
  return Math.round((performance.now() - S.shownAt) / 100) / 10;
}

function save() {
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

function reject(reason) {
  if (!S.crop) return;
  commit({ status: "rejected", reject_reason: reason, color: S.color });
}

function commit(body) {
  if (readOnly()) return;
  const crop = S.crop;
  crop.done = true;
  delete S.drafts[crop.image];
  enqueue(crop.image, body, elapsed());
  S.lastSaved = { ...crop, img: undefined, ready: undefined, etag: S.etags[crop.image] || crop.etag };
  const what = body.status === "rejected" ? `Rejected ${crop.image.split("/").pop()} (${prettyName(body.reject_reason)})` : `Saved ${crop.image.split("/").pop()}`;
  toast($("offline").hidden ? what : `${what}: queued until the server is back`, "ok");
  if (crop.mode === "edit" && new URLSearchParams(location.search).has("image")) {
    history.replaceState(null, "", location.pathname);
  }
  if (crop.mode === "edit" && S.returnTo) { backToReview(crop.image); return; }
  nextCrop();
}

// An edit opened from Review goes back there once the save is on the server.
async function backToReview(image) {
  const target = S.returnTo;
  S.refused.delete(image);
  const deadline = Date.now() + 10000;
  while (S.outbox.some((it) => it.image === image) && Date.now() < deadline) {
    await new Promise((r) => setTimeout(r, 50));
  }
  if (S.refused.has(image)) return;  // the error stays on screen, and so does the crop
  if (S.outbox.some((it) => it.image === image)) {
    toast("Saved on this device; it is sent when the server is back.", "error");
    S.returnTo = null;
    nextCrop();
    return;
  }
  location.href = target;
}

async function skip() {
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

async function back() {
  if (!S.lastSaved || (S.crop && S.crop.image === S.lastSaved.image)) return;
  if (S.crop && S.crop.mode === "queue") S.queue.unshift(S.crop);
  await openForEdit(S.lastSaved.image, { mine: true });
}

function setColor(color) {
  S.color = color;
  render();
  if (S.points.every(Boolean)) liveCheck();
}

function undo() {
  if (!S.history.length) return;
  S.future.push(JSON.stringify(S.points));
  S.points = JSON.parse(S.history.pop());
  S.confirm = null;
  S.warnings = [];
  hideBanner();
  render();
  if (S.points.every(Boolean)) liveCheck();
}

function redo() {
  if (!S.future.length) return;
  S.history.push(JSON.stringify(S.points));
  S.points = JSON.parse(S.future.pop());
  render();
  if (S.points.every(Boolean)) liveCheck();
}

function nudge(dx, dy) {
  if (readOnly()) return;
  const i = S.selected ?? S.lastTouched;
  if (i == null || !S.points[i] || S.points[i].v === 0) return;
  snapshot();
  const p = S.points[i];
  S.points[i] = { ...p, ...clampToCrop({ x: p.x + dx, y: p.y + dy }) };
  render();
  if (S.points.every(Boolean)) liveCheck();
}

// --- banners, toasts, help -----------------------------------------------------------------------

function showBanner(text, keysHtml, danger = false) {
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

function hideBanner() {
  S.rejectMode = false;  // the banner is reject mode's only sign: once hidden, the mode is over
  $("banner").hidden = true;
}

let toastTimer = null;
function toast(text, kind = "") {
  const t = $("toast");
  t.textContent = text;
  t.className = `toast ${kind}`;
  t.hidden = false;
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => { t.hidden = true; }, kind === "error" ? 8000 : 2500);
}

function startReject() {
  S.rejectMode = true;
  const b = $("banner");
  b.replaceChildren(el("div", { text: "Reject this crop: press the reason's digit or tap it (Esc cancels)" }));
  const reasons = el("div", { class: "reasons" });
  S.tpl.reject_reasons.forEach((r, i) => {
    const k = el("button", { class: "reason", type: "button" });
    k.append(el("kbd", { text: String(i + 1) }), ` ${prettyName(r)}`);
    k.addEventListener("click", () => { hideBanner(); reject(r); });
    reasons.append(k);
  });
  b.append(reasons);
  b.classList.add("danger");
  b.hidden = false;
}

// --- keys -------------------------------------------------------------------------------------

function onKey(e) {
  if (e.target instanceof HTMLInputElement || !$("name-modal").hidden || !$("conflict").hidden) return;
  if (e.ctrlKey || e.metaKey || e.altKey) return;
  const k = e.key;
  if (k === "?") { $("help").hidden = !$("help").hidden; e.preventDefault(); return; }
  if (k === " ") { S.spaceDown = true; $("stage-wrap").classList.add("can-pan"); e.preventDefault(); return; }
  if (k === "Escape") {
    $("help").hidden = true;
    S.selected = null;
    hideBanner();
    render();
    return;
  }
  if (!$("help").hidden || !S.crop) return;
  if (S.rejectMode) {
    e.preventDefault();
    const d = Number(k);
    if (d >= 1 && d <= S.tpl.reject_reasons.length) {
      hideBanner();
      reject(S.tpl.reject_reasons[d - 1]);
    } else if (k !== "Shift") {
      hideBanner();
    }
    return;
  }
  const step = e.shiftKey ? 1 : NUDGE;
  switch (k) {
    case "1": case "2": case "3": case "4": case "5": case "6":
      S.selected = Number(k) - 1;
      render();
      break;
    case "ArrowLeft": nudge(-step, 0); break;
    case "ArrowRight": nudge(step, 0); break;
    case "ArrowUp": nudge(0, -step); break;
    case "ArrowDown": nudge(0, step); break;
    case "z": undo(); break;
    case "Z": redo(); break;
    case "x": case "X": {
      const i = nextIndex();
      if (i != null) place(i, 0, 0, 0);
      break;
    }
    case "r": case "R": startReject(); break;
    case "c": case "C": {
      const all = S.tpl.cone_colors;
      const j = all.indexOf(S.color);
      setColor(all[(j + (k === "C" ? all.length - 1 : 1)) % all.length]);
      break;
    }
    case "s": case "S": skip(); break;
    case "b": case "B": back(); break;
    case "f": case "F":
      if (S.points.every(Boolean)) { flipLeftRight(); save(); }
      break;
    case "Enter":
      if (S.checking === S.crop) break;  // the check decides: it saves, or holds for this key
      if (S.points.every(Boolean)) save();
      else whyNotSave();
      break;
    case "+": case "=": zoomBy(1.25); break;
    case "-": case "_": zoomBy(0.8); break;
    case "0": refit(); break;
    case "l": case "L": S.loupe = !S.loupe; if (!S.loupe) $("loupe").hidden = true; break;
    default: return;
  }
  e.preventDefault();
}


// --- the toolbar: every key as a button, for touch screens ------------------------------------

function setupToolbar() {
  const pick = $("tb-color");
  pick.replaceChildren(...S.tpl.cone_colors.map((c) => el("option", { value: c, text: prettyName(c) })));
  pick.addEventListener("change", () => { setColor(pick.value); pick.blur(); });
  const actions = {
    "tb-undo": undo, "tb-redo": redo, "tb-x": () => { const i = nextIndex(); if (i != null) place(i, 0, 0, 0); },
    "tb-reject": startReject, "tb-skip": skip, "tb-back": back, "tb-fit": refit,
    "tb-save": () => { if (S.checking !== S.crop) save(); },
    "tb-zoom-in": () => zoomBy(1.25), "tb-zoom-out": () => zoomBy(0.8),
    "tb-pan": () => {
      S.panMode = !S.panMode;
      $("tb-pan").classList.toggle("on", S.panMode);
      $("stage-wrap").classList.toggle("can-pan", S.panMode);
    },
    "tb-help": () => { $("help").hidden = false; },
  };
  for (const [id, fn] of Object.entries(actions)) {
    $(id).addEventListener("click", (e) => { e.currentTarget.blur(); if (S.crop || id === "tb-help") fn(); });
  }
}

// --- the interface other scripts hook into (pre-label drafts, say) ---------------------------------

/** The labeling page's state and actions, for scripts that add to it (import from "./label.js"). */
export const labeler = {
  /** The crop on screen: {image, url, width, height, color, mode}, or null. */
  get crop() { return S.crop; },
  /** The six points: null (not placed) or {x, y, v} in image pixels. */
  get points() { return S.points.map((p) => (p ? { ...p } : null)); },
  get color() { return S.color; },
  /** Replace the draft's points (undoable) and optionally its colour; nothing is saved.
   *  `check: false` when `finish()` follows, which checks them itself. */
  setPoints(points, { color = null, check = true } = {}) {
    snapshot();
    S.points = points.map((p) => (p ? { x: p.x, y: p.y, v: p.v ?? 2 } : null));
    if (color) S.color = color;
    S.selected = null;
    S.confirm = null;
    hideBanner();
    render();
    if (check && S.points.every(Boolean)) liveCheck();
  },
  /** Select point `i` (0-based): the next click re-places it. */
  select(i) { S.selected = i; render(); },
  /** Redraw the crop, its points and the side panel. */
  draw() { render(); },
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

// --- start ------------------------------------------------------------------------------------

async function askName() {
  return new Promise((resolve) => {
    $("name-modal").hidden = false;
    $("name-input").focus();
    $("name-form").onsubmit = async (ev) => {
      ev.preventDefault();
      try {
        const r = await api("POST", "/api/session", { json: { labeler: $("name-input").value.trim() } });
        setCsrf(r.body.csrf_token);
        $("name-modal").hidden = true;
        resolve(r.body);
      } catch (e) {
        toast(e.message, "error");
      }
    };
  });
}

async function start() {
  loadOutbox();
  saveOutbox();
  let session;
  try {
    session = await getSession();
    S.tpl = (await api("GET", "/api/template")).body;
  } catch {
    $("stage-msg").textContent = "Cannot reach the server; retrying…";
    setTimeout(start, 3000);
    return;
  }
  if (!session.labeler) {
    if (session.auth) { location.href = `/login?next=${encodeURIComponent(location.pathname + location.search)}`; return; }
    session = await askName();
  }
  S.me = session.labeler;
  S.role = session.role;
  if (!$("who")) $("pending").before(el("span", { class: "who", id: "who", text: S.me }));
  const overlay = $("overlay");
  overlay.addEventListener("pointerdown", onPointerDown);
  overlay.addEventListener("pointermove", onPointerMove);
  overlay.addEventListener("pointerup", onPointerUp);
  overlay.addEventListener("pointercancel", onPointerUp);
  overlay.addEventListener("pointerleave", () => { $("loupe").hidden = true; });
  overlay.addEventListener("pointerleave", () => { S.mouse.over = false; });
  const wrap = $("stage-wrap");
  wrap.addEventListener("wheel", (e) => { if (S.crop) { e.preventDefault(); zoomAt(e.deltaY < 0 ? 1.25 : 0.8, e.clientX, e.clientY); } }, { passive: false });
  wrap.addEventListener("pointerdown", onPanStart, true);  // before the overlay places a point
  wrap.addEventListener("pointermove", onPanMove);
  wrap.addEventListener("pointerup", onPanEnd);
  wrap.addEventListener("pointercancel", onPanEnd);
  wrap.addEventListener("auxclick", (e) => e.preventDefault());
  document.addEventListener("keydown", onKey);
  document.addEventListener("keyup", (e) => { if (e.key === " ") { S.spaceDown = false; wrap.classList.remove("can-pan"); } });
  $("help").addEventListener("click", (e) => { if (e.target === $("help")) $("help").hidden = true; });
  $("help-close").addEventListener("click", () => { $("help").hidden = true; });
  setupToolbar();
  window.addEventListener("resize", () => { if (!S.zoom) { layout(); render(); } });
  window.addEventListener("online", flush);
  flush();
  const image = new URLSearchParams(location.search).get("image");
  if (image && document.referrer) {
    const from = new URL(document.referrer);
    if (from.origin === location.origin && from.pathname === "/review") S.returnTo = from.pathname + from.search;
  }
  if (image) {
    await openForEdit(image);
    fill();
  } else {
    await nextCrop();
  }
}

start();
