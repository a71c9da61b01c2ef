// Keys, and the toolbar that gives every key a button for touch screens.
import { el, prettyName } from "../common.js";
import { $, S, NUDGE } from "./state.js";
import { hideBanner } from "./ui.js";
import { render, zoomBy, refit } from "./view.js";
import { hideLoupe } from "./loupe.js";
import { undo, redo, nudge, notInCrop, setColor } from "./edit.js";
import { save, reject, startReject, whyNotSave, flipLeftRight } from "./save.js";
import { skip, back } from "./crops.js";

function onKey(e) {
  if (e.target instanceof HTMLInputElement || !$("name-modal").hidden || !$("conflict").hidden) return;
  const k = e.key;
  // Ctrl/Cmd+Z and Ctrl/Cmd+Shift+Z (and Ctrl+Y) as in every editor; other chords are the browser's.
  if ((e.ctrlKey || e.metaKey) && !e.altKey && S.crop && $("help").hidden && !S.rejectMode) {
    const z = k === "z" || k === "Z", y = k === "y" || k === "Y";
    if (z || y) {
      e.preventDefault();
      if (z && !e.shiftKey) undo(); else redo();
      return;
    }
  }
  if (e.ctrlKey || e.metaKey || e.altKey) return;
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
    case "x": case "X": notInCrop(); break;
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
    case "l": case "L": S.loupe = !S.loupe; if (!S.loupe) hideLoupe(); break;
    default: return;
  }
  e.preventDefault();
}

function setupToolbar() {
  const pick = $("tb-color");
  pick.replaceChildren(...S.tpl.cone_colors.map((c) => el("option", { value: c, text: prettyName(c) })));
  pick.addEventListener("change", () => { setColor(pick.value); pick.blur(); });
  const actions = {
    "tb-undo": undo, "tb-redo": redo, "tb-x": notInCrop,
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

/** Listen to the keyboard and the toolbar. */
export function attachKeys() {
  const wrap = $("stage-wrap");
  document.addEventListener("keydown", onKey);
  document.addEventListener("keyup", (e) => { if (e.key === " ") { S.spaceDown = false; wrap.classList.remove("can-pan"); } });
  $("help").addEventListener("click", (e) => { if (e.target === $("help")) $("help").hidden = true; });
  $("help-close").addEventListener("click", () => { $("help").hidden = true; });
  setupToolbar();
}
