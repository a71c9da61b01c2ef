// The conflict dialog: someone else saved the crop after it was opened; keep mine or take theirs.
import { el, svgEl, drawCone, pointsOf, prettyName } from "../common.js";
import { $, S } from "./state.js";
import { render } from "./view.js";

function thumb(container, url, width, height, points) {
  container.replaceChildren();
  const s = Math.max(1, Math.floor(Math.min(300 / width, 300 / height)));
  const img = el("img", { src: url, width: width * s, height: height * s, alt: "" });
  const svg = svgEl("svg", { viewBox: `0 0 ${width} ${height}`, preserveAspectRatio: "none" });
  drawCone(svg, S.tpl, points, { px: s, radius: 3.5 });
  container.append(img, svg);
}

/** Ask which version wins; resolves "mine" or "theirs" (theirs is then on screen). */
export function resolveConflict(item, body) {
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
