// The review page: a grid of labelled crops (click to edit), or a queue of one big crop at a time
// to accept (A), return with a note (R) or edit (E), arrows or the Previous/Next buttons between
// crops. The page's URL names the crop shown (at=), so an Edit that comes back (the label page
// follows its return=) goes on from that crop. A crop fixed after a return shows the return's
// note, who returned it, and its points then beside the points now.
import { api, el, svgEl, drawCone, pointsOf, prettyName, CONE_COLORS, HttpError } from "./common.js";
import { whoIsHere } from "./ask_name.js";

const $ = (id) => document.getElementById(id);
const form = $("filters");
const FILTERS = ["labeler", "status", "review", "color", "warnings", "disagreement", "model"];
const NOTE_MAX = 500;
const SEEK_LIMIT = 500;  // pages of this size while finding the crop an Edit came back to
const R = { tpl: null, me: null, role: null, mode: "grid", next: null, items: [], pos: 0, more: null, busy: false, at: null };
window.__review = R;

function query(after, limit = 120) {
  const q = new URLSearchParams();
  for (const [k, v] of new FormData(form)) if (v) q.set(k, v);
  q.set("limit", String(limit));
  if (after) q.set("after", after);
  return q;
}

function pageQuery() {
  const q = query();
  q.delete("limit");
  if (R.mode === "queue") q.set("mode", "queue");
  const item = R.mode === "queue" ? R.items[R.pos] : null;
  if (item) q.set("at", item.name);
  return q;
}

function setUrl() {
  const q = pageQuery().toString();
  history.replaceState(null, "", q ? `?${q}` : location.pathname);
}

function canReview() {
  return R.role === "reviewer" || R.role === "admin";
}

// The label page comes back to `return` once the edit is saved: this page, at this crop.
function editUrl(item) {
  const back = pageQuery();
  back.set("at", item.name);
  return `/label?image=${encodeURIComponent(item.image)}&return=${encodeURIComponent(`/review?${back}`)}`;
}

function fixedSince(item) {
  const a = item.annotation;
  return Boolean(a && !a.review && item.last_return);
}

function reviewPill(a) {
  if (!a || !a.review) return null;
  const cls = a.review.state === "accepted" ? "pill ok" : "pill warn";
  return el("span", { class: cls, text: a.review.state, title: a.review.note || "" });
}

function card(item) {
  const a = item.annotation;
  const w = (a && a.width) || 64, h = (a && a.height) || 64;
  const fit = Math.min(140 / w, 140 / h);
  const s = fit >= 1 ? Math.floor(fit) : fit;  // whole multiples keep pixels square
  const inner = el("div", { class: "inner" });
  const img = el("img", { src: item.url, width: w * s, height: h * s, alt: "", loading: "lazy" });
  img.style.imageRendering = "pixelated";
  inner.append(img);
  if (a && a.status === "labeled") {
    const svg = svgEl("svg", { viewBox: `0 0 ${w} ${h}`, preserveAspectRatio: "none" });
    const warned = new Set(item.warnings.flatMap((x) => x.points));
    drawCone(svg, R.tpl, pointsOf(a), { px: s, radius: 2.5, warned });
    inner.append(svg);
  }
  const link = el("a", { class: `card ${a ? a.status : "invalid"}`, href: editUrl(item), title: item.warnings.map((x) => x.message).join("\n") });
  const sub = el("div", { class: "sub" });
  if (a) {
    const dot = el("span", { class: "sw" });
    dot.textContent = "●";
    dot.style.color = CONE_COLORS[a.color] || "#777";
    sub.append(dot, el("span", { text: a.labeler || "?" }), el("span", { text: `r${a.revision}` }));
    if (a.status === "rejected") sub.append(el("span", { class: "pill rej", text: prettyName(a.reject_reason) }));
    const pill = reviewPill(a);
    if (pill) sub.append(pill);
    if (fixedSince(item)) sub.append(el("span", { class: "pill fixed", text: "fixed", title: `returned by ${item.last_return.by}: ${item.last_return.note}` }));
  } else {
    sub.append(el("span", { class: "pill warn", text: "invalid file" }));
  }
  if (item.warnings.length) sub.append(el("span", { class: "pill warn", text: `${item.warnings.length} warning${item.warnings.length > 1 ? "s" : ""}` }));
  link.append(el("div", { class: "thumb" }, inner), el("div", { class: "meta" }, el("div", { class: "nm", text: item.name }), sub));
  return link;
}

function addLabelers(names) {
  const sel = form.elements.labeler;
  const have = new Set([...sel.options].map((o) => o.value));
  for (const name of names) if (!have.has(name)) sel.append(el("option", { value: name, text: name }));
}

async function fetchPage(after, limit) {
  const r = await api("GET", `/api/annotations?${query(after, limit)}`);
  $("count").textContent = `${r.body.matched} crop${r.body.matched === 1 ? "" : "s"}`;
  addLabelers(r.body.labelers);
  if (r.body.has_predictions || form.elements.model.value) $("model-filter").hidden = false;
  return r.body;
}

async function loadGrid(append = false) {
  const body = await fetchPage(append ? R.next : null);
  const grid = $("grid");
  if (!append) grid.replaceChildren();
  for (const item of body.items) grid.append(card(item));
  R.next = body.next;
  $("more").hidden = !R.next;
}

// --- queue mode ------------------------------------------------------------------------------

async function loadQueue() {
  const at = R.at;
  R.at = null;  // once: a change of filters starts from the first crop
  const body = await fetchPage(null, at ? SEEK_LIMIT : undefined);
  R.items = body.items;
  R.more = body.next;
  R.pos = 0;
  if (at) {
    // The crop the reviewer was on, or the first after it if it no longer matches the filters
    // (accepted meanwhile); crops before it stay reachable with Previous.
    while (!R.items.some((it) => it.name >= at) && R.more) await moreQueue(SEEK_LIMIT);
    const i = R.items.findIndex((it) => it.name >= at);
    R.pos = i >= 0 ? i : R.items.length;
  }
  showItem();
}

async function moreQueue(limit) {
  if (!R.more) return false;
  const body = await fetchPage(R.more, limit);
  R.items.push(...body.items);
  R.more = body.next;
  return body.items.length > 0;
}

function fact(label, value) {
  return el("div", { class: "fact" }, el("span", { class: "k", text: label }), el("span", { class: "v", text: value }));
}

function showItem() {
  const item = R.items[R.pos];
  const inner = $("rq-inner");
  inner.replaceChildren();
  $("rq-empty").hidden = Boolean(item);
  $("rq-actions").hidden = !item || !canReview();
  $("rq-readonly").hidden = !item || canReview();
  closeReturn();
  $("rq-prev").disabled = R.pos <= 0;
  $("rq-next").disabled = !item;
  $("rq-fix").hidden = true;
  if (R.mode === "queue") setUrl();
  if (!item) {
    $("rq-name").textContent = "–";
    $("rq-facts").replaceChildren();
    $("rq-note").hidden = true;
    $("rq-pos").textContent = R.items.length ? `end of ${R.items.length}` : "";
    return;
  }
  const a = item.annotation;
  const w = (a && a.width) || 64, h = (a && a.height) || 64;
  const stage = $("rq-stage");
  const fit = Math.min((stage.clientWidth - 32) / w, (stage.clientHeight - 32) / h);
  const s = fit >= 1 ? Math.floor(fit) : fit;
  const img = el("img", { src: item.url, width: Math.round(w * s), height: Math.round(h * s), alt: item.name });
  img.style.imageRendering = "pixelated";
  inner.append(img);
  const before = fixedSince(item) ? item.last_return : null;
  if ((a && a.status === "labeled") || (before && before.keypoints)) {
    const svg = svgEl("svg", { viewBox: `0 0 ${w} ${h}`, preserveAspectRatio: "none" });
    if (before) drawBefore(svg, before, a, s);
    if (a && a.status === "labeled") drawCone(svg, R.tpl, pointsOf(a), { px: s, radius: 5, warned: new Set(item.warnings.flatMap((x) => x.points)) });
    inner.append(svg);
  }
  $("rq-name").textContent = item.name;
  const facts = [];
  if (a) {
    facts.push(fact("labeler", a.labeler || "?"), fact("status", a.status === "rejected" ? `rejected: ${prettyName(a.reject_reason)}` : "labelled"),
      fact("colour", prettyName(a.color || "unknown_cone")), fact("revision", `r${a.revision}`),
      fact("review", a.review ? `${a.review.state} by ${a.review.by}` : before ? "fixed after a return, not reviewed since" : "not reviewed"));
    if (a.edited_by) facts.push(fact("edited by", a.edited_by));
  } else {
    facts.push(fact("file", "invalid: edit it on the label page"));
  }
  if (item.disagreement_px != null) facts.push(fact("second labeling", `${item.disagreement_px.toFixed(2)} px apart`));
  if (item.model_px != null) facts.push(fact("model", `${item.model_px.toFixed(2)} px away`));
  for (const warn of item.warnings) facts.push(el("div", { class: "fact warn", text: warn.message }));
  $("rq-facts").replaceChildren(...facts);
  const note = $("rq-note");
  note.hidden = !(a && a.review && a.review.note);
  if (!note.hidden) note.replaceChildren(el("div", { text: `Note from ${a.review.by}: ${a.review.note}` }));
  if (before) showFix(item, before);
  $("rq-pos").textContent = `${R.pos + 1} of ${R.items.length}${R.more ? "+" : ""}`;
  const next = R.items[R.pos + 1];
  if (next) new Image().src = next.url;  // the next crop is ready when A is pressed
}

// The points the reviewer returned (hollow rings), each joined to where it is now.
function drawBefore(svg, before, a, s) {
  const now = a && a.status === "labeled" ? pointsOf(a) : [];
  pointsOf(before).forEach((p, i) => {
    if (!p || p.v === 0) return;
    const q = now[i];
    if (q && q.v !== 0 && Math.hypot(q.x - p.x, q.y - p.y) > 0.05) {
      svg.append(svgEl("line", { x1: p.x, y1: p.y, x2: q.x, y2: q.y, class: "moved", "vector-effect": "non-scaling-stroke" }));
    }
    svg.append(svgEl("circle", { cx: p.x, cy: p.y, r: 6 / s, class: `pt-before pt-before-${i}`, stroke: R.tpl.keypoint_colors[i], "vector-effect": "non-scaling-stroke" }));
  });
}

function moves(before, a) {
  if (!a || a.status !== "labeled" || !before.keypoints || !a.keypoints) return null;
  const now = pointsOf(a);
  return pointsOf(before).map((p, i) => (p && now[i] ? Math.hypot(now[i].x - p.x, now[i].y - p.y) : null));
}

function showFix(item, before) {
  const a = item.annotation;
  const when = new Date(before.at).toLocaleString([], { dateStyle: "medium", timeStyle: "short" });
  const rows = [
    el("div", { class: "fix-head", text: `Returned by ${before.by} · ${when} · r${before.revision}` }),
    el("div", { class: "fix-note", text: before.note }),
    el("div", { text: `Fixed by ${a.edited_by || a.labeler || "?"} · r${a.revision}` }),
  ];
  const d = moves(before, a);
  if (d) {
    const moved = d.map((v, i) => [v, i]).filter(([v]) => v != null && v > 0.05);
    rows.push(el("div", { class: "fix-moves", text: moved.length
      ? `Moved: ${moved.map(([v, i]) => `${i + 1} ${prettyName(R.tpl.keypoints[i])} ${v.toFixed(1)} px`).join(", ")}`
      : "No point moved." }));
    rows.push(el("div", { class: "hint", text: "Rings: the points as returned; dots: the points now." }));
  } else if (a.status === "rejected") {
    rows.push(el("div", { text: `Now rejected: ${prettyName(a.reject_reason)}` }));
  }
  const box = $("rq-fix");
  box.replaceChildren(...rows);
  box.hidden = false;
}

function toast(text, kind = "") {
  const t = $("toast");
  t.textContent = text;
  t.className = `toast ${kind}`;
  t.hidden = false;
  clearTimeout(toast.timer);
  toast.timer = setTimeout(() => { t.hidden = true; }, kind === "error" ? 8000 : 2500);
}

async function move(step) {
  const to = R.pos + step;
  if (to < 0) return;
  if (to >= R.items.length && !(await moreQueue())) {
    R.pos = R.items.length;  // past the end: nothing left with these filters
    showItem();
    return;
  }
  R.pos = to;
  showItem();
}

async function review(state, note = null) {
  const item = R.items[R.pos];
  if (!item || R.busy) return;
  if (!canReview()) { toast("Only reviewers accept or return crops.", "error"); return; }
  R.busy = true;
  try {
    const r = await api("POST", `/api/reviews/${item.image}`, { json: { state, note }, headers: { "If-Match": `"${item.etag}"` } });
    item.annotation = r.body.annotation;
    item.etag = r.body.etag;
    toast(state === "accepted" ? `Accepted ${item.name}` : `Returned ${item.name} to ${item.annotation.labeler}`, "ok");
    await move(1);
  } catch (e) {
    if (e instanceof HttpError && e.status === 412 && e.body) {
      item.annotation = e.body.current;
      item.etag = e.body.etag;
      showItem();
      toast(`${item.name} changed since it was shown: this is the current version, review it again.`, "error");
    } else {
      toast(`Not saved: ${e.message}`, "error");
    }
  } finally {
    R.busy = false;
  }
}

function openReturn() {
  if (!R.items[R.pos] || !canReview()) return;
  $("rq-return-form").hidden = false;
  $("rq-note-input").value = "";
  noteLeft();
  $("rq-note-input").focus();
}

function closeReturn() {
  $("rq-return-form").hidden = true;
}

function noteLeft() {
  $("rq-note-left").textContent = `${NOTE_MAX - $("rq-note-input").value.length} left`;
}

function submitReturn() {
  const note = $("rq-note-input").value.trim();
  if (!note) { toast("Say what to fix: a return needs a note.", "error"); return; }
  closeReturn();
  review("returned", note);
}

function edit() {
  const item = R.items[R.pos];
  if (item) location.href = editUrl(item);
}

function onKey(e) {
  if (R.mode !== "queue" || e.ctrlKey || e.metaKey || e.altKey) return;
  if (!$("rq-return-form").hidden) {
    if (e.key === "Escape") { e.preventDefault(); closeReturn(); }
    else if (e.key === "Enter" && !e.shiftKey) { e.preventDefault(); submitReturn(); }
    return;
  }
  if (e.target.closest && e.target.closest("select, input, textarea")) return;
  const k = e.key.toLowerCase();
  if (k === "a") { e.preventDefault(); review("accepted"); }
  else if (k === "r") { e.preventDefault(); openReturn(); }
  else if (k === "e") { e.preventDefault(); edit(); }
  else if (e.key === "ArrowRight") { e.preventDefault(); move(1); }
  else if (e.key === "ArrowLeft") { e.preventDefault(); move(-1); }
}

// --- modes and start ---------------------------------------------------------------------------

function setMode(mode) {
  R.mode = mode;
  document.body.classList.toggle("review-queue", mode === "queue");
  $("grid").hidden = mode === "queue";
  $("more").parentElement.hidden = mode === "queue";
  $("rq").hidden = mode !== "queue";
  $("mode-grid").classList.toggle("active", mode === "grid");
  $("mode-queue").classList.toggle("active", mode === "queue");
  if (mode === "queue" && !new URLSearchParams(location.search).has("review") && !form.elements.review.value) {
    form.elements.review.value = "none";  // the queue is of crops nobody reviewed yet
  }
  setUrl();
  return mode === "queue" ? loadQueue() : loadGrid();
}

async function start() {
  const session = await whoIsHere("Who is reviewing?");
  if (!session) return;
  R.me = session.labeler;
  R.role = session.role;
  R.tpl = (await api("GET", "/api/template")).body;
  const colors = form.elements.color;
  for (const c of R.tpl.cone_colors) colors.append(el("option", { value: c, text: prettyName(c) }));
  const params = new URLSearchParams(location.search);
  for (const k of FILTERS) {
    if (params.get(k)) {
      if (k === "labeler") addLabelers([params.get(k)]);
      form.elements[k].value = params.get(k);
    }
  }
  form.addEventListener("change", () => {
    setUrl();
    if (R.mode === "queue") loadQueue(); else loadGrid();
  });
  $("more").addEventListener("click", () => loadGrid(true));
  $("mode-grid").addEventListener("click", () => setMode("grid"));
  $("mode-queue").addEventListener("click", () => setMode("queue"));
  $("rq-accept").addEventListener("click", () => review("accepted"));
  $("rq-return").addEventListener("click", openReturn);
  $("rq-edit").addEventListener("click", edit);
  $("rq-prev").addEventListener("click", () => move(-1));
  $("rq-next").addEventListener("click", () => move(1));
  $("rq-return-cancel").addEventListener("click", closeReturn);
  $("rq-note-input").addEventListener("input", noteLeft);
  $("rq-return-form").addEventListener("submit", (e) => { e.preventDefault(); submitReturn(); });
  document.addEventListener("keydown", onKey);
  window.addEventListener("resize", () => { if (R.mode === "queue") showItem(); });
  R.at = params.get("at");
  await setMode(params.get("mode") === "queue" ? "queue" : "grid");
}

start();
