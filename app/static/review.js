// The review page: a grid of labelled crops with their points, filters, click to edit.
import { api, requireLabeler, el, svgEl, drawCone, pointsOf, prettyName, CONE_COLORS } from "./common.js";

const $ = (id) => document.getElementById(id);
const form = $("filters");
let tpl = null;
let next = null;

function query(after) {
  const q = new URLSearchParams();
  for (const [k, v] of new FormData(form)) if (v) q.set(k, v);
  q.set("limit", "120");
  if (after) q.set("after", after);
  return q;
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
    drawCone(svg, tpl, pointsOf(a), { px: s, radius: 2.5, warned });
    inner.append(svg);
  }
  const link = el("a", { class: `card ${a ? a.status : "invalid"}`, href: `/label?image=${encodeURIComponent(item.image)}`, title: item.warnings.map((x) => x.message).join("\n") });
  const sub = el("div", { class: "sub" });
  if (a) {
    const dot = el("span", { class: "sw" });
    dot.textContent = "●";
    dot.style.color = CONE_COLORS[a.color] || "#777";
    sub.append(dot, el("span", { text: a.labeler || "?" }), el("span", { text: `r${a.revision}` }));
    if (a.status === "rejected") sub.append(el("span", { class: "pill rej", text: prettyName(a.reject_reason) }));
  } else {
    sub.append(el("span", { class: "pill warn", text: "invalid file" }));
  }
  if (item.warnings.length) sub.append(el("span", { class: "pill warn", text: `${item.warnings.length} warning${item.warnings.length > 1 ? "s" : ""}` }));
  link.append(el("div", { class: "thumb" }, inner), el("div", { class: "meta" }, el("div", { class: "nm", text: item.name }), sub));
  return link;
}

async function load(append = false) {
  const r = await api("GET", `/api/annotations?${query(append ? next : null)}`);
  const grid = $("grid");
  if (!append) grid.replaceChildren();
  for (const item of r.body.items) grid.append(card(item));
  next = r.body.next;
  $("more").hidden = !next;
  $("count").textContent = `${r.body.matched} crop${r.body.matched === 1 ? "" : "s"}`;
  const sel = form.elements.labeler;
  const have = new Set([...sel.options].map((o) => o.value));
  for (const name of r.body.labelers) if (!have.has(name)) sel.append(el("option", { value: name, text: name }));
}

async function start() {
  if (!(await requireLabeler())) return;
  tpl = (await api("GET", "/api/template")).body;
  const colors = form.elements.color;
  for (const c of tpl.cone_colors) colors.append(el("option", { value: c, text: prettyName(c) }));
  const params = new URLSearchParams(location.search);
  for (const k of ["labeler", "status", "color", "warnings"]) {
    if (params.get(k)) {
      if (k === "labeler") form.elements.labeler.append(el("option", { value: params.get(k), text: params.get(k) }));
      form.elements[k].value = params.get(k);
    }
  }
  form.addEventListener("change", () => {
    history.replaceState(null, "", `?${query()}`);
    load();
  });
  $("more").addEventListener("click", () => load(true));
  await load();
}

start();
