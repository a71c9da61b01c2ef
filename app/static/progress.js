// The progress page: totals, per-labeler counts, review counts, reject rate and median time per
// crop; the precision and pre-label tables. A column has one name in every table (the keypoint
// columns are numbered 1-6 as on the label page, with the short name).
import { api, el, svgEl, prettyName } from "./common.js";
import { whoIsHere } from "./ask_name.js";

const $ = (id) => document.getElementById(id);

function fmt(k, v) {
  if (v == null) return "–";
  if (k === "reject_rate") return `${(v * 100).toFixed(1)} %`;
  if (k === "median_seconds") return `${v.toFixed(1)} s`;
  return v.toLocaleString();
}

async function load() {
  let p;
  try {
    p = (await api("GET", "/api/progress")).body;
  } catch (e) {
    $("updated").textContent = `Could not load progress: ${e.message}`;
    return;
  }
  for (const node of document.querySelectorAll("[data-k]")) {
    const v = node.dataset.k.split(".").reduce((o, k) => (o == null ? o : o[k]), p);
    node.textContent = fmt(node.dataset.k, v);
  }
  const total = Math.max(p.total, 1);
  $("bar-done").style.width = `${(p.labeled / total) * 100}%`;
  $("bar-rej").style.width = `${(p.rejected / total) * 100}%`;
  const body = $("labelers").tBodies[0];
  body.replaceChildren(...p.labelers.map((l) => {
    const who = encodeURIComponent(l.labeler);
    const name = el("a", { href: `/review?labeler=${who}`, text: l.labeler });
    const r = l.review || {};
    const count = (state, v) => el("td", { class: "num" },
      v ? el("a", { href: `/review?labeler=${who}&review=${state}`, text: fmt("n", v) }) : fmt("n", v));
    return el("tr", {},
      el("td", {}, name),
      el("td", { class: "num", text: fmt("n", l.labeled) }),
      el("td", { class: "num", text: fmt("n", l.rejected) }),
      el("td", { class: "num", text: fmt("n", l.total) }),
      count("accepted", r.accepted), count("returned", r.returned), count("none", r.awaiting),
      el("td", { class: "num", text: fmt("reject_rate", l.reject_rate) }),
      el("td", { class: "num", text: fmt("median_seconds", l.median_seconds) }));
  }));
  if (!p.labelers.length) body.append(el("tr", {}, el("td", { colspan: 9, class: "hint", text: "Nobody has labelled anything yet." })));
  labelCells($("labelers"));
  renderPrelabels(p);
  $("updated").textContent = `Updated ${new Date().toLocaleTimeString()} · refreshes every 10 s`;
}

// Each cell names its column, for the phone, where a labeler's row is a card (progress.css).
function labelCells(table) {
  const heads = [...table.tHead.rows[0].cells].map((th) => th.textContent);
  for (const row of table.tBodies[0].rows) [...row.cells].forEach((td, i) => { td.dataset.label = heads[i] || ""; });
}

let tpl = null;

function px(v) {
  return v == null ? "–" : v.toFixed(2);
}

// A small bar per keypoint (its colour), on one scale for every row, so labelers compare at a glance.
function bars(meanPx, scale) {
  const w = 120, h = 28, bw = w / 6;
  const svg = svgEl("svg", { width: w, height: h, viewBox: `0 0 ${w} ${h}`, class: "kp-bars" });
  tpl.keypoints.forEach((kp, i) => {
    const v = meanPx[kp];
    const bh = v == null ? 0 : Math.max(1, (v / scale) * (h - 2));
    const bar = svgEl("rect", { x: i * bw + 2, y: h - bh, width: bw - 4, height: bh, fill: tpl.keypoint_colors[i] });
    bar.append(svgEl("title", {}));
    bar.firstChild.textContent = `${kp}: ${px(v)} px`;
    svg.append(bar);
  });
  return svg;
}

async function loadAgreement() {
  let a;
  try {
    a = (await api("GET", "/api/agreement")).body;
  } catch (e) {
    $("agreement-note").textContent = `Could not load the precision figures: ${e.message}`;
    return;
  }
  $("over-head").textContent = `Over ${a.threshold_px} px`;
  const rows = [];
  const all = [...Object.entries(a.gold).map(([w, f]) => [w, "gold", f]), ...Object.entries(a.overlap).map(([w, f]) => [w, "overlap", f])];
  const scale = Math.max(1, ...all.flatMap(([, , f]) => a.keypoints.map((k) => f.mean_px[k] || 0)));
  for (const [who, kind, f] of all) {
    rows.push(el("tr", {},
      el("td", {}, el("a", { href: `/review?labeler=${encodeURIComponent(who)}`, text: who })),
      el("td", { text: kind }),
      el("td", { class: "num", text: String(f.crops) }),
      ...a.keypoints.map((k) => el("td", { class: "num", text: px(f.mean_px[k]) })),
      el("td", { class: "num", text: px(f.mean_px.all) }),
      el("td", { class: "num", text: f.mean_norm.all == null ? "–" : `${(f.mean_norm.all * 100).toFixed(1)} %` }),
      el("td", { class: "num", text: f.over == null ? "–" : `${(f.over * 100).toFixed(0)} %` }),
      el("td", {}, bars(f.mean_px, scale))));
  }
  const body = $("agreement").tBodies[0];
  body.replaceChildren(...rows);
  if (!rows.length) body.append(el("tr", {}, el("td", { colspan: 13, class: "hint", text: "No gold answers or twice-labelled crops yet (conedata gold add, conedata serve --overlap F)." })));
}

// Pre-labels (label/draft.js): per labeler and overall, accepted as is / corrected / mean px moved.
function renderPrelabels(p) {
  const row = (who, f) => el("tr", {},
    el("td", { text: who }),
    el("td", { class: "num", text: fmt("n", f.as_is) }),
    el("td", { class: "num", text: fmt("n", f.corrected) }),
    ...tpl.keypoints.map((name) => f.mean_correction_px[name]).map((v, i) =>
      el("td", { class: "num", title: prettyName(tpl.keypoints[i]), text: v == null ? "–" : `${v.toFixed(2)} px` })));
  const body = $("prelabels").tBodies[0];
  const rows = p.labelers.filter((l) => l.prelabels && l.prelabels.as_is + l.prelabels.corrected)
    .map((l) => row(l.labeler, l.prelabels));
  if (p.prelabels && p.prelabels.as_is + p.prelabels.corrected) rows.push(row("all", p.prelabels));
  else rows.push(el("tr", {}, el("td", { colspan: 9, class: "hint", text: "No label started from a model's draft yet." })));
  body.replaceChildren(...rows);
}

// "base_left" -> "bL", "stripe_bottom_left" -> "sbL": the initials, the side in capitals.
function short(name) {
  const words = name.split("_");
  return words.slice(0, -1).map((w) => w[0]).join("") + words[words.length - 1][0].toUpperCase();
}

function keypointHeads() {
  for (const table of document.querySelectorAll("table.table")) {
    table.querySelectorAll("th.kp").forEach((th, i) => {
      th.textContent = `${i + 1} ${short(tpl.keypoints[i])}`;
      th.title = `${i + 1}: ${prettyName(tpl.keypoints[i])}`;
    });
  }
}

whoIsHere("Who is looking?").then(async (s) => {
  if (!s) return;
  tpl = (await api("GET", "/api/template")).body;
  keypointHeads();
  load();
  loadAgreement();
  setInterval(load, 10000);
  setInterval(loadAgreement, 30000);
});
