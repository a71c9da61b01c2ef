// Shared by every page: the API client (session, CSRF) and SVG drawing of a labelled cone.

export const SVG_NS = "http://www.w3.org/2000/svg";

let csrfToken = document.querySelector('meta[name="csrf-token"]')?.content || "";

export function setCsrf(token) {
  csrfToken = token;
}

export class HttpError extends Error {
  constructor(status, body) {
    super((body && body.message) || `HTTP ${status}`);
    this.status = status;
    this.body = body;
  }
}

// fetch() with the CSRF header, JSON in and out; throws HttpError for 4xx/5xx and TypeError
// when the network is down. Returns {status, body, etag}.
export async function api(method, url, { json, headers = {}, timeout = 15000 } = {}) {
  const h = { "X-CSRF-Token": csrfToken, ...headers };
  let body;
  if (json !== undefined) {
    h["Content-Type"] = "application/json";
    body = JSON.stringify(json);
  }
  const ctrl = new AbortController();
  const timer = setTimeout(() => ctrl.abort(), timeout);
  let resp;
  try {
    resp = await fetch(url, { method, headers: h, body, credentials: "same-origin", signal: ctrl.signal });
  } catch (e) {
    throw new TypeError(`network: ${e.message || e}`);
  } finally {
    clearTimeout(timer);
  }
  let data = null;
  const type = resp.headers.get("Content-Type") || "";
  if (resp.status !== 204 && type.includes("json")) {
    try { data = await resp.json(); } catch { data = null; }
  }
  const etag = (resp.headers.get("ETag") || "").replace(/^W\//, "").replace(/"/g, "") || null;
  if (resp.status >= 400) throw new HttpError(resp.status, data);
  return { status: resp.status, body: data, etag };
}

export async function getSession() {
  const { body } = await api("GET", "/api/session");
  setCsrf(body.csrf_token);
  return body;
}

export function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c);
  return e;
}

export function svgEl(tag, attrs = {}) {
  const e = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  return e;
}

export const CONE_COLORS = {
  blue_cone: "#2f6bff",
  yellow_cone: "#ffd400",
  orange_cone: "#ff7a1a",
  large_orange_cone: "#ff4f00",
  unknown_cone: "#9aa3ad",
};

// Draw points and skeleton of an annotation into `svg` (viewBox in image pixels).
// `px` is the size of one image pixel on screen, so markers keep a constant screen size.
export function drawCone(svg, tpl, points, { px = 1, warned = new Set(), warnedEdges = new Set(), selected = null, radius = 4 } = {}) {
  const r = radius / px;
  for (const [a, b] of tpl.skeleton) {
    const pa = points[a], pb = points[b];
    if (!pa || !pb || pa.v === 0 || pb.v === 0) continue;
    const bad = warnedEdges.has(`${a}-${b}`);
    svg.append(svgEl("line", {
      x1: pa.x, y1: pa.y, x2: pb.x, y2: pb.y, class: bad ? "edge warn" : "edge",
      stroke: bad ? "#ff3b3b" : "rgba(255,255,255,0.85)", "stroke-width": bad ? 2.2 : 1.2,
      "vector-effect": "non-scaling-stroke", "stroke-dasharray": pa.v === 1 || pb.v === 1 ? "4 3" : "none",
    }));
  }
  points.forEach((p, i) => {
    if (!p || p.v === 0) return;
    const color = tpl.keypoint_colors[i];
    const bad = warned.has(i);
    if (bad) {
      svg.append(svgEl("circle", { cx: p.x, cy: p.y, r: r * 2.1, fill: "none", stroke: "#ff3b3b",
        "stroke-width": 2, "vector-effect": "non-scaling-stroke", class: "pt-warn" }));
    }
    if (i === selected) {
      svg.append(svgEl("circle", { cx: p.x, cy: p.y, r: r * 1.8, fill: "none", stroke: "#fff",
        "stroke-width": 1.5, "vector-effect": "non-scaling-stroke", "stroke-dasharray": "3 2" }));
    }
    svg.append(svgEl("circle", {
      cx: p.x, cy: p.y, r, class: `pt pt-${i}`, "data-i": i,
      fill: p.v === 1 ? "rgba(0,0,0,0.35)" : color, stroke: p.v === 1 ? color : "#000",
      "stroke-width": p.v === 1 ? 2 : 1, "vector-effect": "non-scaling-stroke",
    }));
    // A one-pixel-of-screen dot marks the exact position inside the marker.
    svg.append(svgEl("circle", { cx: p.x, cy: p.y, r: 0.9 / px, fill: "#000", "pointer-events": "none" }));
  });
}

// Annotation JSON -> [{x, y, v}] | null per point.
export function pointsOf(ann) {
  if (!ann || !ann.keypoints) return [null, null, null, null, null, null];
  return ann.keypoints.map(([x, y], i) => ({ x, y, v: ann.visibility ? ann.visibility[i] : 2 }));
}

export function warnSets(warnings) {
  const warned = new Set();
  const warnedEdges = new Set();
  for (const w of warnings || []) {
    for (const i of w.points) warned.add(i);
    for (const a of w.points) for (const b of w.points) warnedEdges.add(`${a}-${b}`);
  }
  return { warned, warnedEdges };
}

export function prettyName(s) {
  return String(s).replace(/_/g, " ");
}

// Pages other than /label need a name; /label asks for it (no-auth) or the login page does.
export async function requireLabeler() {
  const s = await getSession();
  if (!s.labeler) {
    location.href = s.auth ? `/login?next=${encodeURIComponent(location.pathname + location.search)}` : "/label";
    return null;
  }
  return s;
}
