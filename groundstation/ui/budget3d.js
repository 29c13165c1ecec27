// The 3D view's render budget, loaded into viser's page (the /viser/ iframe) before viser's own code.
// viser's client redraws the scene every animation frame; in software WebGL on a small machine that
// takes the CPU the camera of the page needs. Here the page's animation frames are rationed:
//  * render on change: a frame is drawn only after a scene message from the server, or while the
//    operator moves the view (pointer, wheel, keys), and then at most MAX_FPS frames a second;
//  * otherwise one frame every IDLE_PERIOD_MS (a floor, so nothing is left undrawn for long).
// window.__budget3d counts drawn and messages (read by tests).
(function () {
  "use strict";
  if (window.__budget3d) return;
  const MAX_FPS = 5;
  const IDLE_PERIOD_MS = 2000;
  const MESSAGE_HOLD_MS = 100;   // frames drawn after a scene message (lets transitions settle)
  const INPUT_HOLD_MS = 700;     // frames drawn after the operator's input (damped camera motion)
  const COALESCE_MS = 60;        // messages this close together are one burst, drawn once
  let burstStart = -1e9;
  const nativeRaf = window.requestAnimationFrame.bind(window);
  const stats = (window.__budget3d = { frames: 0, messages: 0, inputs: 0, maxFps: MAX_FPS });
  let queue = new Map(), nextId = 1, scheduled = false, timer = null, lastFrame = 0;
  let dirtyUntil = performance.now() + 2000;   // loading

  // The page asks for half resolution (viser's fixedDpr) when WebGL is software (no GPU): then
  // multisampling goes too, its cost in software is per sample.
  stats.software = new URLSearchParams(location.search).has("fixedDpr");
  if (stats.software) {
    const getContext = HTMLCanvasElement.prototype.getContext;
    HTMLCanvasElement.prototype.getContext = function (type, attrs) {
      if (type === "webgl" || type === "webgl2") attrs = Object.assign({}, attrs, { antialias: false });
      return getContext.call(this, type, attrs);
    };
  }

  function run(t) {
    scheduled = false; timer = null;
    lastFrame = performance.now();
    const cbs = queue; queue = new Map();
    stats.frames++;
    for (const cb of cbs.values()) { try { cb(t); } catch (e) { setTimeout(() => { throw e; }); } }
  }

  function schedule() {
    if (scheduled || !queue.size) return;
    const now = performance.now();
    const period = now < dirtyUntil ? 1000 / MAX_FPS : IDLE_PERIOD_MS;
    // a burst of scene messages (the server sends what fell due together) is drawn once: the frame
    // waits COALESCE_MS after the burst's first message (later ones do not push it further)
    const wait = Math.max(lastFrame + period - now, burstStart + COALESCE_MS - now);
    scheduled = true;
    if (wait <= 1) nativeRaf(run);
    else timer = setTimeout(() => { timer = null; nativeRaf(run); }, wait);
  }

  function markDirty(ms) {
    dirtyUntil = Math.max(dirtyUntil, performance.now() + ms);
    if (timer !== null) {   // waiting out the idle period: a change is due sooner
      clearTimeout(timer); timer = null; scheduled = false;
    }
    schedule();
  }
  window.__budget3dMarkDirty = markDirty;

  window.requestAnimationFrame = function (cb) { const id = nextId++; queue.set(id, cb); schedule(); return id; };
  window.cancelAnimationFrame = function (id) { queue.delete(id); };

  const onMessage = () => {
    stats.messages++;
    const now = performance.now();
    if (burstStart <= lastFrame) burstStart = now;   // the first message since the last frame
    markDirty(MESSAGE_HOLD_MS);
  };
  const NativeWS = window.WebSocket;
  window.WebSocket = class extends NativeWS {
    constructor(...args) { super(...args); this.addEventListener("message", onMessage); }
  };
  if (window.Worker) {
    const NativeWorker = window.Worker;
    window.Worker = class extends NativeWorker {
      constructor(...args) { super(...args); this.addEventListener("message", onMessage); }
    };
  }
  const onInput = () => { stats.inputs++; markDirty(INPUT_HOLD_MS); };
  for (const ev of ["pointerdown", "pointermove", "pointerup", "wheel", "keydown", "keyup", "touchmove", "resize"]) {
    window.addEventListener(ev, onInput, { capture: true, passive: true });
  }
})();
