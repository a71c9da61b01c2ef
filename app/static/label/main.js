// The labeling page: six clicks per cone, keyboard for everything else, an outbox for saves.
// Its modules: state.js (the one shared state, undo), view.js (the canvas, zoom), loupe.js,
// pointer.js and keys.js (input), edit.js (changes to the points), save.js, crops.js (the
// queue), outbox.js and conflict.js (offline saves), draft.js (a model's draft), api.js.
import { api, getSession, setCsrf, el } from "../common.js";
import { $, S, RENEW_MS } from "./state.js";
import { toast } from "./ui.js";
import { layout, render } from "./view.js";
import { loadOutbox, saveOutbox, flush } from "./outbox.js";
import { fill, nextCrop, openForEdit, renewClaim, loadRecent } from "./crops.js";
import { attachPointer } from "./pointer.js";
import { attachKeys } from "./keys.js";
import { startDraft } from "./draft.js";

async function askName() {
  return new Promise((resolve) => {
    $("name-modal").hidden = false;
    $("name-input").focus();
    $("name-form").onsubmit = async (ev) => {
      ev.preventDefault();
      try {
        const r = await api("POST", "/api/session", { json: { labeler: $("name-input").value.trim() } });
        setCsrf(r.body.csrf_token);
        $("name-modal").hidden = true;
        resolve(r.body);
      } catch (e) {
        toast(e.message, "error");
      }
    };
  });
}

async function start() {
  loadOutbox();
  saveOutbox();
  let session;
  try {
    session = await getSession();
    S.tpl = (await api("GET", "/api/template")).body;
  } catch {
    $("stage-msg").textContent = "Cannot reach the server; retrying…";
    setTimeout(start, 3000);
    return;
  }
  if (!session.labeler) {
    if (session.auth) { location.href = `/login?next=${encodeURIComponent(location.pathname + location.search)}`; return; }
    session = await askName();
  }
  S.me = session.labeler;
  S.role = session.role;
  loadRecent();
  if (!$("who")) $("pending").before(el("span", { class: "who", id: "who", text: S.me }));
  attachPointer();
  attachKeys();
  window.addEventListener("resize", () => { if (!S.zoom) { layout(); render(); } });
  window.addEventListener("online", flush);
  setInterval(() => { if (document.visibilityState === "visible") renewClaim(); }, RENEW_MS);
  flush();
  const image = new URLSearchParams(location.search).get("image");
  const back = new URLSearchParams(location.search).get("return") || document.referrer;  // review.js's Edit names it
  if (image && back) {
    const from = new URL(back, location.origin);
    if (from.origin === location.origin && from.pathname === "/review") S.returnTo = from.pathname + from.search;
  }
  if (image) {
    await openForEdit(image);
    if (!S.returnTo) fill();  // an edit from Review goes back there: it claims no other crop
  } else {
    await nextCrop();
  }
}

startDraft();
start();
