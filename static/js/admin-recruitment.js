// The recruitment panel: copy buttons (data-copy="<id of the element whose text to copy>").
// Uses the Clipboard API where the page may (https or localhost), else selects the text and
// falls back to document.execCommand("copy"). No dependencies.
(function () {
  "use strict";

  function say(text) {
    const status = document.getElementById("copy-status");
    if (status) status.textContent = text;
  }

  function selectText(node) {
    const range = document.createRange();
    range.selectNodeContents(node);
    const selection = window.getSelection();
    selection.removeAllRanges();
    selection.addRange(range);
  }

  async function copy(button) {
    const source = document.getElementById(button.dataset.copy);
    if (!source) return;
    const text = source.textContent.trim();
    try {
      if (!navigator.clipboard || !window.isSecureContext) throw new Error("no clipboard");
      await navigator.clipboard.writeText(text);
    } catch (err) {
      selectText(source);
      if (!document.execCommand || !document.execCommand("copy")) {
        say("Selected: press Ctrl+C (⌘C) to copy.");
        return;
      }
    }
    button.dataset.copied = "true";
    button.textContent = "Copied";
    say(`Copied ${text}`);
    setTimeout(() => {
      button.textContent = "Copy";
      delete button.dataset.copied;
    }, 2000);
  }

  document.addEventListener("click", (event) => {
    const button = event.target.closest("button.copy-button");
    if (button) copy(button);
  });
})();
