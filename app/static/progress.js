// The progress page: totals, per-labeler counts, reject rate and median time per crop.
import { api, el, requireLabeler } from "./common.js";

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
  for (const node of document.querySelectorAll("[data-k]")) node.textContent = fmt(node.dataset.k, p[node.dataset.k]);
  const total = Math.max(p.total, 1);
  $("bar-done").style.width = `${(p.labeled / total) * 100}%`;
  $("bar-rej").style.width = `${(p.rejected / total) * 100}%`;
  const body = $("labelers").tBodies[0];
  body.replaceChildren(...p.labelers.map((l) => {
    const name = el("a", { href: `/review?labeler=${encodeURIComponent(l.labeler)}`, text: l.labeler });
    return el("tr", {},
      el("td", {}, name),
      el("td", { class: "num", text: fmt("n", l.labeled) }),
      el("td", { class: "num", text: fmt("n", l.rejected) }),
      el("td", { class: "num", text: fmt("n", l.total) }),
      el("td", { class: "num", text: fmt("reject_rate", l.reject_rate) }),
      el("td", { class: "num", text: fmt("median_seconds", l.median_seconds) }));
  }));
  if (!p.labelers.length) body.append(el("tr", {}, el("td", { colspan: 6, class: "hint", text: "Nobody has labelled anything yet." })));
  $("updated").textContent = `Updated ${new Date().toLocaleTimeString()} · refreshes every 10 s`;
}

requireLabeler().then((s) => {
  if (!s) return;
  load();
  setInterval(load, 10000);
});
