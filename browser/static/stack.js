// MI Browser stack viewer: flip through a focus stack, zoom and pan with every view locked.
//
// Frames are preloaded as decoded Image objects; showing frame k only swaps each view's src to
// an already decoded image, so flipping has no visible delay. The shared view state is
// {scale, cx, cy}: screen (CSS) pixels per image pixel and the image point at the centre of
// every viewport. All views show the reference pixel grid, so one state locks them together.
"use strict";

(function () {
  const dataEl = document.getElementById("viewer-data");
  const viewer = document.getElementById("viewer");
  if (!dataEl || !viewer) {
    return;
  }
  const data = JSON.parse(dataEl.textContent);
  const n = data.n;
  const frameViews = Object.keys(data.frames);
  const frameImgs = {};
  for (const view of frameViews) {
    frameImgs[view] = document.getElementById("img-" + view);
  }
  const icons = Array.from(document.querySelectorAll(".frame-icon"));
  const frameLabel = document.getElementById("frame-label");
  const zoomLabel = document.getElementById("zoom-label");
  const viewports = Array.from(document.querySelectorAll(".viewport"));
  const preloaded = {}; // view -> [Image], kept referenced so the decoded images stay cached
  let current = 0;

  // -- frames --------------------------------------------------------------------------
  function showFrame(k) {
    k = Math.max(0, Math.min(n - 1, Math.round(k)));
    for (const view of frameViews) {
      const img = frameImgs[view];
      const ready = preloaded[view] && preloaded[view][k];
      img.src = ready ? ready.src : data.frames[view][k];
      img.dataset.frame = String(k);
      img.alt = img.alt.replace(/frame \d+$/, "frame " + k);
    }
    icons.forEach(function (icon, i) {
      icon.classList.toggle("active", i === k);
      icon.setAttribute("aria-pressed", i === k ? "true" : "false");
    });
    frameLabel.textContent = data.labels[k];
    viewer.dataset.frame = String(k);
    current = k;
    return k;
  }

  function preload() {
    const decoding = [];
    for (const view of frameViews) {
      preloaded[view] = data.frames[view].map(function (url) {
        const image = new Image();
        image.src = url;
        decoding.push(image.decode().catch(function () {}));
        return image;
      });
    }
    return Promise.all(decoding).then(function () {
      document.body.dataset.ready = "1";
    });
  }

  // -- zoom and pan (all views locked) -------------------------------------------------
  const state = { fit: true, scale: 1, cx: 0, cy: 0 };

  function imageSize(img) {
    return { w: img.naturalWidth || 1, h: img.naturalHeight || 1 };
  }

  function fitScale(viewport, size) {
    return Math.min(viewport.clientWidth / size.w, viewport.clientHeight / size.h);
  }

  function reference() {
    // The first frame view defines the grid (and the fit) for every view.
    const img = frameImgs[frameViews[0]] || viewports[0].querySelector("img");
    return { viewport: img.parentElement, size: imageSize(img) };
  }

  function apply() {
    for (const viewport of viewports) {
      const img = viewport.querySelector("img");
      const size = imageSize(img);
      // Keep each viewport's box in the image's aspect so "fit" shows the whole frame.
      viewport.style.aspectRatio = size.w + " / " + size.h;
      const scale = state.fit ? fitScale(viewport, size) : state.scale;
      const cx = state.fit ? size.w / 2 : state.cx;
      const cy = state.fit ? size.h / 2 : state.cy;
      const tx = viewport.clientWidth / 2 - cx * scale;
      const ty = viewport.clientHeight / 2 - cy * scale;
      img.style.width = size.w + "px";
      img.style.height = size.h + "px";
      img.style.transform = "translate(" + tx + "px, " + ty + "px) scale(" + scale + ")";
      img.classList.toggle("pixelated", scale >= 2);
    }
    const shown = state.fit ? "fit" : formatScale(state.scale);
    zoomLabel.textContent = shown;
    viewer.dataset.zoom = shown;
  }

  function formatScale(scale) {
    return scale >= 1 ? (Math.round(scale * 100) / 100) + ":1" : "1:" + Math.round(100 / scale) / 100;
  }

  function leaveFit() {
    if (state.fit) {
      const ref = reference();
      state.scale = fitScale(ref.viewport, ref.size);
      state.cx = ref.size.w / 2;
      state.cy = ref.size.h / 2;
      state.fit = false;
    }
  }

  // Zoom to `scale`, keeping the image point under (px, py) of `viewport` where it is.
  function zoomTo(scale, viewport, px, py) {
    leaveFit();
    scale = Math.max(0.05, Math.min(32, scale));
    if (viewport) {
      const dx = px - viewport.clientWidth / 2;
      const dy = py - viewport.clientHeight / 2;
      const ix = state.cx + dx / state.scale;
      const iy = state.cy + dy / state.scale;
      state.cx = ix - dx / scale;
      state.cy = iy - dy / scale;
    }
    state.scale = scale;
    apply();
  }

  function fit() {
    state.fit = true;
    apply();
  }

  function panBy(dx, dy) {
    leaveFit();
    state.cx -= dx / state.scale;
    state.cy -= dy / state.scale;
    apply();
  }

  // -- input ---------------------------------------------------------------------------
  icons.forEach(function (icon, i) {
    icon.addEventListener("mouseenter", function () { showFrame(i); });
    icon.addEventListener("focus", function () { showFrame(i); });
    icon.addEventListener("click", function () { showFrame(i); });
  });

  function onWheel(event) {
    event.preventDefault();
    if (event.ctrlKey || event.metaKey) {
      const rect = event.currentTarget.getBoundingClientRect();
      const factor = event.deltaY < 0 ? 1.25 : 0.8;
      zoomTo((state.fit ? fitScale(reference().viewport, reference().size) : state.scale) * factor,
        event.currentTarget, event.clientX - rect.left, event.clientY - rect.top);
    } else if (event.deltaY !== 0) {
      showFrame(current + (event.deltaY > 0 ? 1 : -1));
    }
  }
  for (const viewport of viewports) {
    viewport.addEventListener("wheel", onWheel, { passive: false });
  }
  document.getElementById("frame-icons").addEventListener("wheel", onWheel, { passive: false });

  let drag = null;
  for (const viewport of viewports) {
    viewport.addEventListener("pointerdown", function (event) {
      drag = { x: event.clientX, y: event.clientY };
      viewport.setPointerCapture(event.pointerId);
      viewport.classList.add("dragging");
    });
    viewport.addEventListener("pointermove", function (event) {
      if (!drag) {
        return;
      }
      panBy(event.clientX - drag.x, event.clientY - drag.y);
      drag = { x: event.clientX, y: event.clientY };
    });
    const end = function () {
      drag = null;
      viewport.classList.remove("dragging");
    };
    viewport.addEventListener("pointerup", end);
    viewport.addEventListener("pointercancel", end);
    viewport.addEventListener("dblclick", function (event) {
      const rect = viewport.getBoundingClientRect();
      if (!state.fit && state.scale === 1) {
        fit();
      } else {
        zoomTo(1, viewport, event.clientX - rect.left, event.clientY - rect.top);
      }
    });
  }

  for (const button of document.querySelectorAll("[data-zoom]")) {
    button.addEventListener("click", function () {
      const what = button.dataset.zoom;
      if (what === "fit") {
        fit();
      } else if (what === "in" || what === "out") {
        leaveFit();
        zoomTo(state.scale * (what === "in" ? 2 : 0.5));
      } else {
        zoomTo(Number(what));
      }
    });
  }

  document.addEventListener("keydown", function (event) {
    if (event.altKey || event.ctrlKey || event.metaKey) {
      return;
    }
    const keys = {
      ArrowDown: function () { showFrame(current + 1); },
      ArrowRight: function () { showFrame(current + 1); },
      ArrowUp: function () { showFrame(current - 1); },
      ArrowLeft: function () { showFrame(current - 1); },
      Home: function () { showFrame(0); },
      End: function () { showFrame(n - 1); },
      "0": fit,
      "1": function () { zoomTo(1); },
      "+": function () { leaveFit(); zoomTo(state.scale * 2); },
      "=": function () { leaveFit(); zoomTo(state.scale * 2); },
      "-": function () { leaveFit(); zoomTo(state.scale * 0.5); },
    };
    if (keys[event.key]) {
      event.preventDefault();
      keys[event.key]();
    }
  });

  window.addEventListener("resize", apply);
  for (const viewport of viewports) {
    viewport.querySelector("img").addEventListener("load", apply);
  }

  // For tests and the curious: the viewer's state and controls.
  window.mitk = {
    showFrame: showFrame,
    zoomTo: zoomTo,
    fit: fit,
    panBy: panBy,
    get frame() { return current; },
    get view() { return { fit: state.fit, scale: state.scale, cx: state.cx, cy: state.cy }; },
    ready: preload(),
  };
  apply();
})();
