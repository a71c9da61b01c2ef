// Who is on the review and progress pages. On a server without logins they ask for the name
// themselves: sending the person to the label page for it would claim crops there before they
// asked for one (the label page's own question is followed by its first claim).
import { api, el, getSession, requireLabeler } from "./common.js";

export async function whoIsHere(title) {
  const s = await getSession();
  if (s.labeler) return s;
  if (s.auth) return requireLabeler();  // to the login page, and back here after it
  const input = el("input", { id: "ask-name-input", maxlength: "40", autocomplete: "nickname", required: "" });
  const form = el("form", { id: "ask-name-form" }, el("label", { text: "Your name " }, input),
    el("button", { class: "primary", type: "submit", text: "Start" }));
  const msg = el("p", { class: "hint", text: "This server runs without logins (loopback only)." });
  document.body.append(el("div", { class: "modal", id: "ask-name" }, el("div", { class: "modal-box" }, el("h2", { text: title }), form, msg)));
  input.focus();
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    try {
      await api("POST", "/api/session", { json: { labeler: input.value.trim() } });
      location.reload();  // the top bar shows the name
    } catch (e) {
      msg.textContent = e.message;
    }
  });
  return null;
}
