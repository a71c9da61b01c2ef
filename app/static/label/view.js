// The canvas: the crop's size and place on screen (fit, zoom), its points and the side panel.
import { svgEl, el, drawCone, warnSets, prettyName, CONE_COLORS } from "../common.js";
import { $, S, nextIndex } from "./state.js";
import { drawLoupe } from "./loupe.js";
import { coarse } from "./ui.js";

function fitScale() {
  const wrap = $("stage-wrap");
  const margin = wrap.clientWidth < 600 ? 8 : 48;  // on a phone the crop fills the width
  const fit = Math.min((wrap.clientWidth - margin) / S.crop.width, (wrap.clientHeight - margin) / S.crop.height);
  return fit >= 2 ? Math.floor(fit) : Math.max(fit, 0.25);
}

export function layout() {
  if (!S.crop || S.crop.unreadable) return;  // none, or one that cannot be read (crops.js says so)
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

export function placeStage() {
  const st = $("stage");
  st.style.left = `${Math.round(S.pan.x)}px`;
  st.style.top = `${Math.round(S.pan.y)}px`;
}

export function render() {
  if (!S.crop || S.crop.unreadable) return;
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

/** The side panel alone (the points' rows, diagram, colour, warnings). */
export function renderPanel() {
  if (S.crop && !S.crop.unreadable) renderSide(warnSets(S.warnings).warned);
}

function renderSide(warned) {
  // A model draft on screen: its points fill the rows, and nothing is "next" until it is cleared.
  const draft = S.draftShown && !S.points.some(Boolean) ? S.draftShown : null;
  const next = draft ? null : nextIndex();
  const list = $("points");
  list.replaceChildren();
  S.tpl.keypoints.forEach((name, i) => {
    const p = S.points[i];
    const d = draft && draft[i];
    const state = d ? `${d.x.toFixed(2)}, ${d.y.toFixed(2)} draft`
      : !p ? "" : p.v === 0 ? "not in crop" : p.v === 1 ? "occluded" : `${p.x.toFixed(2)}, ${p.y.toFixed(2)}`;
    const li = el("li", { class: [p ? "placed" : "", d ? "drafted" : "", i === next ? "next" : "", warned.has(i) ? "warn" : ""].join(" ") },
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
  const note = $("draft-note");
  note.hidden = !draft;
  note.textContent = draft ? (coarse() ? "Model draft: Accept saves these points (checked first); drag one to correct it, Clear to place your own."
    : "Model draft: Enter or Accept saves these points (checked first); drag one or press 1–6 to correct it, Backspace or Clear to place your own.") : "";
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

export function updateInfo() {
  const c = S.crop;
  const sized = c && !c.unreadable;
  $("crop-name").textContent = c ? c.image.split("/").pop() : "–";
  $("crop-size").textContent = sized ? `${c.width} × ${c.height} px` : c ? "unreadable" : "–";
  $("zoom").textContent = sized ? `${Math.round(S.scale * 100)} %${S.zoom ? "" : " (fit)"}` : "–";
  $("queue-info").textContent = c && c.mode === "edit" ? "editing" : `${S.queue.length} ahead`;
}

// Continuous image coordinates: (0, 0) is the top-left corner of the top-left pixel.
export function toImage(clientX, clientY) {
  const r = $("crop").getBoundingClientRect();
  return { x: ((clientX - r.left) / r.width) * S.crop.width, y: ((clientY - r.top) / r.height) * S.crop.height };
}

export function clampToCrop(p) {
  return { x: Math.min(Math.max(p.x, 0), S.crop.width), y: Math.min(Math.max(p.y, 0), S.crop.height) };
}

// --- zoom -------------------------------------------------------------------------------------

// Zoom by `f` keeping the image point under (clientX, clientY) where it is on screen.
export function zoomAt(f, clientX, clientY) {
  if (!S.crop || S.crop.unreadable) return;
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

export function zoomBy(f) {
  const r = $("stage-wrap").getBoundingClientRect();
  zoomAt(f, r.left + r.width / 2, r.top + r.height / 2);
}

export function refit() {
  S.zoom = null;
  layout();
  render();
}
