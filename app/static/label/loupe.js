// The loupe: the image under the pointer, magnified, with the points placed so far.
import { $, S } from "./state.js";
import { toImage } from "./view.js";

export function drawLoupe(clientX, clientY) {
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
  const off = 28;
  let left = clientX + off, top = clientY - size - off;
  if (left + size > window.innerWidth) left = clientX - size - off;
  if (top < 0) top = clientY + off;
  loupe.style.left = `${left}px`;
  loupe.style.top = `${top}px`;
  loupe.hidden = false;
}

export function hideLoupe() {
  $("loupe").hidden = true;
}
