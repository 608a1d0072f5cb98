// The rerun viewer beside a page's recordings (markup from book/_ext/rerun_viewer.py).
// The viewer starts when its frame comes near the screen (it is a 43 MB WebAssembly program);
// a page opened from file:// shows the note instead, since browsers do not load WebAssembly there.
(function () {
  "use strict";

  function viewerUrl(box, recording) {
    // The viewer wants an absolute address for the recording.
    const url = new URL(recording, window.location.href).href;
    return box.dataset.viewer + "?hide_welcome_screen&persist=0&notebook=0&url=" +
      encodeURIComponent(url);
  }

  function setUp(box) {
    const frame = box.querySelector("iframe.carrl-rerun-frame");
    const choice = box.querySelector("select.carrl-rerun-choice");
    if (window.location.protocol === "file:") {
      box.querySelector(".carrl-rerun-offline").hidden = false;
      frame.remove();
      if (choice) choice.disabled = true;
      return;
    }
    let observer = null;
    const show = () => {
      if (observer) observer.disconnect();
      const next = new URL(viewerUrl(box, choice ? choice.value : box.dataset.recording),
        window.location.href).href;
      if (frame.src !== next) frame.src = next;  // the same again would restart the viewer
    };
    if (choice) choice.addEventListener("change", show);
    if (!("IntersectionObserver" in window)) {
      show();
      return;
    }
    observer = new IntersectionObserver((entries) => {
      if (entries.some((entry) => entry.isIntersecting)) show();
    }, { rootMargin: "200px" });
    observer.observe(frame);
  }

  function start() {
    document.querySelectorAll(".carrl-rerun").forEach(setUp);
  }

  if (document.readyState === "loading") {
    document.addEventListener("DOMContentLoaded", start);
  } else {
    start();
  }
})();
