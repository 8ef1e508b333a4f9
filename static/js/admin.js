// Admin pages: confirm dangerous form submissions (forms with data-confirm). No dependencies.
(function () {
  "use strict";

  document.addEventListener("submit", (event) => {
    const form = event.target;
    if (!(form instanceof HTMLFormElement) || !form.dataset.confirm) return;
    if (!window.confirm(form.dataset.confirm)) event.preventDefault();
  });

  // A form shown again with errors: move the focus to its summary (read out, in view).
  document.addEventListener("DOMContentLoaded", () => {
    const summary = document.getElementById("error-summary");
    if (summary) summary.focus();
  });

  // Small DOM helper shared by the admin scripts.
  function el(name, attrs, parent, text) {
    const node = document.createElement(name);
    for (const [key, value] of Object.entries(attrs || {})) node.setAttribute(key, String(value));
    if (text !== undefined && text !== null) node.textContent = String(text);
    if (parent) parent.appendChild(node);
    return node;
  }

  // "1 participant", "2 participants": a count with its noun in the right number.
  function count(n, one, many) {
    return `${n} ${Number(n) === 1 ? one : many || `${one}s`}`;
  }

  window.RDYN_ADMIN = Object.assign(window.RDYN_ADMIN || {}, { el, count });
})();
