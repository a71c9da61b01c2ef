// The loupe: the image under the pointer, magnified, with the points placed so far.
import { $, S } from "./state.js";
import { toImage } from "./view.js";

export function drawLoupe(clientX, clientY) {
  const loupe = $("loupe");
  if (!S.loupe || !S.crop || S.crop.unreadable || !$("crop").complete) { loupe.hidden = true; return; }
  const p = toImage(clientX, clientY);
  const size = Math.min(180, Math.floor(window.innerWidth * 0.4));
  const dpr = window.devicePixelRatio || 1;
  if (loupe.width !== size * dpr) {
    loupe.width = size * dpr; loupe.height = size * dpr;
    loupe.style.width = loupe.style.height = `${size}px`;
  }
  const mag = Math.min(Math.max(S.scale * 3, 12), 64);   // screen px per image px in the loupe
  const ctx = loupe.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.imageSmoothingEnabled = false;
  ctx.fillStyle = "#000";
  ctx.fillRect(0, 0, size, size);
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
  const at = placeFor(clientX, clientY, size);
  loupe.style.left = `${at.left}px`;
  loupe.style.top = `${at.top}px`;
  loupe.hidden = false;
}

// Where the loupe goes: beside the crop as it shows on screen (right, left, below or above,
// whichever is nearest the pointer and inside the window), so it never hides a point; over the
// side panel or the toolbar if need be. Only a crop zoomed to fill the whole window is covered,
// in the corner farthest from the pointer.
function placeFor(x, y, size) {
  const c = $("crop").getBoundingClientRect(), w = $("stage-wrap").getBoundingClientRect();
  const vis = { left: Math.max(c.left, w.left), top: Math.max(c.top, w.top), right: Math.min(c.right, w.right), bottom: Math.min(c.bottom, w.bottom) };
  const gap = 8, W = window.innerWidth, H = window.innerHeight;
  const clampX = (v) => Math.min(Math.max(v, 0), W - size), clampY = (v) => Math.min(Math.max(v, 0), H - size);
  const spots = [
    { left: vis.right + gap, top: clampY(y - size / 2) },
    { left: vis.left - gap - size, top: clampY(y - size / 2) },
    { left: clampX(x - size / 2), top: vis.bottom + gap },
    { left: clampX(x - size / 2), top: vis.top - gap - size },
  ].filter((s) => s.left >= 0 && s.top >= 0 && s.left + size <= W && s.top + size <= H);
  const dist = (s) => Math.hypot(s.left + size / 2 - x, s.top + size / 2 - y);
  if (spots.length) return spots.reduce((a, b) => (dist(b) < dist(a) ? b : a));
  return { left: x < W / 2 ? W - size : 0, top: y < H / 2 ? H - size : 0 };
}

export function hideLoupe() {
  $("loupe").hidden = true;
}
