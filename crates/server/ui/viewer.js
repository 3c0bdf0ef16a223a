// gpcr's 3D view: two point clouds and their correspondences in raw WebGL (no library).
// The source cloud is stored as aligned (in the target frame); "before" draws it through the
// inverse transform, so the toggle is one uniform. Draws on demand, not in a loop.
"use strict";

(function () {
  const SRC = [1.0, 140 / 255, 0.0];
  const TGT = [0.0, 110 / 255, 1.0];
  const CORR = [61 / 255, 220 / 255, 132 / 255];

  const POINT_VS = `
attribute vec3 a_pos;
uniform mat4 u_mvp;
uniform mat4 u_model;
uniform float u_size;
void main() {
  gl_Position = u_mvp * u_model * vec4(a_pos, 1.0);
  gl_PointSize = u_size;
}`;
  const LINE_VS = `
attribute vec3 a_pos;
attribute float a_side;
uniform mat4 u_mvp;
uniform mat4 u_model;
void main() {
  vec4 p = vec4(a_pos, 1.0);
  gl_Position = u_mvp * (a_side < 0.5 ? u_model * p : p);
}`;
  const FS = `
precision mediump float;
uniform vec3 u_color;
void main() { gl_FragColor = vec4(u_color, 1.0); }`;

  // 4x4 matrices as column-major Float32Array(16) (WebGL's layout).
  const M = {
    identity() { const m = new Float32Array(16); m[0] = m[5] = m[10] = m[15] = 1; return m; },
    mul(a, b) {
      const o = new Float32Array(16);
      for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) {
        let s = 0;
        for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
        o[c * 4 + r] = s;
      }
      return o;
    },
    perspective(fovy, aspect, near, far) {
      const f = 1 / Math.tan(fovy / 2), o = new Float32Array(16);
      o[0] = f / aspect; o[5] = f; o[10] = (far + near) / (near - far); o[11] = -1; o[14] = (2 * far * near) / (near - far);
      return o;
    },
    lookAt(eye, at, up) {
      const z = norm(sub(eye, at)), x = norm(cross(up, z)), y = cross(z, x), o = new Float32Array(16);
      o[0] = x[0]; o[4] = x[1]; o[8] = x[2]; o[12] = -dot(x, eye);
      o[1] = y[0]; o[5] = y[1]; o[9] = y[2]; o[13] = -dot(y, eye);
      o[2] = z[0]; o[6] = z[1]; o[10] = z[2]; o[14] = -dot(z, eye);
      o[15] = 1;
      return o;
    },
    // Row-major 4x4 array of arrays (the API's transform) to column-major.
    fromRows(rows) { const o = new Float32Array(16); for (let r = 0; r < 4; r++) for (let c = 0; c < 4; c++) o[c * 4 + r] = rows[r][c]; return o; },
    // Inverse of a rigid transform given as rows.
    rigidInverseRows(t) {
      const o = [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1]];
      for (let r = 0; r < 3; r++) for (let c = 0; c < 3; c++) o[r][c] = t[c][r];
      for (let r = 0; r < 3; r++) o[r][3] = -(o[r][0] * t[0][3] + o[r][1] * t[1][3] + o[r][2] * t[2][3]);
      return o;
    },
  };
  function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
  function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
  function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
  function norm(a) { const l = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0] / l, a[1] / l, a[2] / l]; }

  function compile(gl, vs, fs) {
    const prog = gl.createProgram();
    for (const [type, src] of [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]]) {
      const s = gl.createShader(type);
      gl.shaderSource(s, src);
      gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error("shader: " + gl.getShaderInfoLog(s));
      gl.attachShader(prog, s);
    }
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error("program: " + gl.getProgramInfoLog(prog));
    return prog;
  }

  /// Keep at most `max` of the `n` points of `xyz` (evenly spread over the file order, which
  /// for depth frames is the image order, so the thinning is uniform over the picture), in a
  /// seeded random order: any prefix is then a uniform sample, which is what the view draws
  /// while it moves.
  function thin(xyz, max) {
    const n = xyz.length / 3, m = Math.min(n, max), step = n / m;
    const out = new Float32Array(m * 3);
    for (let j = 0; j < m; j++) {
      const i = Math.floor(j * step) * 3;
      out[j * 3] = xyz[i]; out[j * 3 + 1] = xyz[i + 1]; out[j * 3 + 2] = xyz[i + 2];
    }
    let seed = 12345;
    for (let j = m - 1; j > 0; j--) {
      seed = (Math.imul(seed, 1103515245) + 12345) >>> 0;
      const k = seed % (j + 1);
      for (let c = 0; c < 3; c++) { const t = out[j * 3 + c]; out[j * 3 + c] = out[k * 3 + c]; out[k * 3 + c] = t; }
    }
    return out;
  }

  /// Parse a binary little-endian PLY (what the server's aligned.ply is): xyz and colours.
  function parsePly(buf) {
    const bytes = new Uint8Array(buf);
    const head = new TextDecoder().decode(bytes.subarray(0, Math.min(bytes.length, 4096)));
    const end = head.indexOf("end_header\n");
    if (!head.startsWith("ply") || end < 0) throw new Error("not a PLY file");
    if (!head.includes("binary_little_endian")) throw new Error("expected binary little-endian PLY");
    const lines = head.slice(0, end).split("\n");
    let n = 0; const props = []; let inVertex = false;
    const size = { float: 4, float32: 4, double: 8, uchar: 1, uint8: 1, int: 4, uint: 4, short: 2, ushort: 2 };
    for (const l of lines) {
      const w = l.trim().split(/\s+/);
      if (w[0] === "element") { inVertex = w[1] === "vertex"; if (inVertex) n = parseInt(w[2], 10); }
      else if (w[0] === "property" && inVertex) props.push({ type: w[1], name: w[2], size: size[w[1]] || 4 });
    }
    let stride = 0; const off = {};
    for (const p of props) { off[p.name] = { at: stride, type: p.type }; stride += p.size; }
    const dv = new DataView(buf, end + "end_header\n".length);
    const xyz = new Float32Array(n * 3);
    const red = off.red ? new Uint8Array(n) : null, green = off.green ? new Uint8Array(n) : null;
    for (let i = 0, b = 0; i < n; i++, b += stride) {
      xyz[i * 3] = dv.getFloat32(b + off.x.at, true);
      xyz[i * 3 + 1] = dv.getFloat32(b + off.y.at, true);
      xyz[i * 3 + 2] = dv.getFloat32(b + off.z.at, true);
      if (red) { red[i] = dv.getUint8(b + off.red.at); green[i] = dv.getUint8(b + off.green.at); }
    }
    return { n, xyz, red, green };
  }

  /// The server's aligned.ply holds the aligned source (orange) then the target (blue).
  function splitAligned(ply) {
    let k = ply.n;
    if (ply.red) {
      for (let i = 0; i < ply.n; i++) if (!(ply.red[i] === 255 && ply.green[i] === 140)) { k = i; break; }
    }
    return { source: ply.xyz.subarray(0, k * 3), target: ply.xyz.subarray(k * 3) };
  }

  class CloudViewer {
    constructor(canvas, opts) {
      this.canvas = canvas;
      this.maxPoints = (opts && opts.maxPoints) || 150000;
      const gl = canvas.getContext("webgl", { antialias: false, alpha: false, preserveDrawingBuffer: false });
      if (!gl) throw new Error("WebGL is not available in this browser");
      this.gl = gl;
      this.points = compile(gl, POINT_VS, FS);
      this.lines = compile(gl, LINE_VS, FS);
      this.buf = { src: gl.createBuffer(), tgt: gl.createBuffer(), corr: gl.createBuffer(), side: gl.createBuffer() };
      this.count = { src: 0, tgt: 0, corr: 0 };
      this.after = true;
      this.linesShown = 50;
      this.model = { after: M.identity(), before: M.identity() };
      this.cam = { yaw: 0, pitch: 0, dist: 3, target: [0, 0, 1], pan: [0, 0, 0], home: null };
      this.pending = false;
      this.onFirstFrame = null;
      this.onFullFrame = null;
      // While the view moves it draws a prefix of each cloud sized to keep frames under
      // ~33 ms (adapted from the animation-frame intervals), then everything once it rests.
      this.moving = false;
      this.motionCount = 40000;
      this.lastFrame = 0;
      this.restTimer = 0;
      this.framesDrawn = 0;
      this.bindInput();
      new ResizeObserver(() => this.request()).observe(canvas);
    }

    /// Show a pair: aligned source and target (target frame), the transform's rows and the
    /// correspondences ({source, target} coordinates in each cloud's own frame).
    setPair(alignedSource, target, transformRows, correspondences) {
      const gl = this.gl;
      const s = thin(alignedSource, this.maxPoints), t = thin(target, this.maxPoints);
      gl.bindBuffer(gl.ARRAY_BUFFER, this.buf.src); gl.bufferData(gl.ARRAY_BUFFER, s, gl.STATIC_DRAW);
      gl.bindBuffer(gl.ARRAY_BUFFER, this.buf.tgt); gl.bufferData(gl.ARRAY_BUFFER, t, gl.STATIC_DRAW);
      this.count.src = s.length / 3; this.count.tgt = t.length / 3;
      this.total = { src: alignedSource.length / 3, tgt: target.length / 3 };
      // Lines: the source end goes through the same model matrix as the source cloud, so it
      // is stored aligned (T s), like the cloud.
      const c = correspondences || [], T = transformRows;
      const pos = new Float32Array(c.length * 6), side = new Float32Array(c.length * 2);
      c.forEach((m, i) => {
        const p = m.source;
        for (let r = 0; r < 3; r++) pos[i * 6 + r] = T[r][0] * p[0] + T[r][1] * p[1] + T[r][2] * p[2] + T[r][3];
        pos.set(m.target, i * 6 + 3);
        side[i * 2] = 0; side[i * 2 + 1] = 1;
      });
      gl.bindBuffer(gl.ARRAY_BUFFER, this.buf.corr); gl.bufferData(gl.ARRAY_BUFFER, pos, gl.STATIC_DRAW);
      gl.bindBuffer(gl.ARRAY_BUFFER, this.buf.side); gl.bufferData(gl.ARRAY_BUFFER, side, gl.STATIC_DRAW);
      this.count.corr = c.length;
      this.model.before = M.fromRows(M.rigidInverseRows(T));
      this.frame(t.length ? t : s);
      // First a quick frame of a uniform subset, the whole clouds 200 ms later.
      this.motionCount = Math.min(40000, this.motionCount);
      this.moved();
    }

    /// Aim the camera at the cloud's centre from the sensor side (camera frame: y down, z ahead).
    frame(xyz) {
      const n = xyz.length / 3;
      const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
      const step = Math.max(1, Math.floor(n / 20000));
      for (let i = 0; i < n; i += step) for (let k = 0; k < 3; k++) {
        const v = xyz[i * 3 + k];
        if (v < lo[k]) lo[k] = v;
        if (v > hi[k]) hi[k] = v;
      }
      const centre = [0, 1, 2].map((k) => (lo[k] + hi[k]) / 2);
      const radius = Math.max(0.1, Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2);
      this.cam.home = { target: centre, dist: radius * 2.2 };
      this.resetView();
    }

    resetView() {
      const h = this.cam.home || { target: [0, 0, 1], dist: 3 };
      Object.assign(this.cam, { yaw: 0, pitch: 0, dist: h.dist, target: h.target.slice(), pan: [0, 0, 0] });
      this.request();
    }

    setAfter(after) { this.after = after; this.request(); }
    setLines(n) { this.linesShown = n; this.request(); }

    request() {
      if (this.pending) return;
      this.pending = true;
      requestAnimationFrame((ts) => {
        this.pending = false;
        // At rest once a frame comes with no move since the last one and 200 ms after the
        // last move (decided here, not in a timer, so that slow frames do not count as rest).
        if (this.moving && !this.movedSinceDraw && performance.now() - this.lastMoved > 200) {
          this.moving = false;
          this.lastFrame = 0;
        }
        this.movedSinceDraw = false;
        this.adapt(ts);
        this.draw();
        // Still moving: come back for the resting frame (a timer that fired while this frame
        // was pending must not leave the view on its subset).
        if (this.moving) this.armRest();
      });
    }

    armRest() {
      clearTimeout(this.restTimer);
      const wait = Math.max(20, 220 - (performance.now() - this.lastMoved));
      this.restTimer = setTimeout(() => this.request(), wait);
    }

    /// The view is moving: draw the motion prefix until 200 ms without a move.
    moved() {
      this.moving = true;
      this.lastMoved = performance.now();
      this.movedSinceDraw = true;
      this.armRest();
      this.request();
    }

    /// Adapt the motion prefix to the interval between consecutive frames while moving.
    /// Shrinks at once (to 20 000 at least) when a frame took over 40 ms, grows by 10% after three frames under
    /// 20 ms in a row (the draw waits for the GPU while moving, so the intervals are honest).
    adapt(ts) {
      if (this.moving && this.lastFrame) {
        const dt = ts - this.lastFrame;
        const most = Math.max(this.count.src, this.count.tgt);
        this.fast = dt < 20 ? (this.fast || 0) + 1 : 0;
        if (dt > 40) this.motionCount = Math.max(20000, Math.floor(this.motionCount * 0.7));
        else if (this.fast >= 3) { this.motionCount = Math.min(most, Math.ceil(this.motionCount * 1.1)); this.fast = 0; }
      }
      this.lastFrame = this.moving ? ts : 0;
    }

    eye() {
      // Orbit: start behind the target's sensor, looking along +z with -y up.
      const c = this.cam, cy = Math.cos(c.yaw), sy = Math.sin(c.yaw), cp = Math.cos(c.pitch), sp = Math.sin(c.pitch);
      const dir = [sy * cp, sp, -cy * cp];
      const at = [c.target[0] + c.pan[0], c.target[1] + c.pan[1], c.target[2] + c.pan[2]];
      return { eye: [at[0] + dir[0] * c.dist, at[1] + dir[1] * c.dist, at[2] + dir[2] * c.dist], at };
    }

    draw() {
      const gl = this.gl, canvas = this.canvas;
      const dpr = Math.min(window.devicePixelRatio || 1, 2);
      const w = Math.max(1, Math.round(canvas.clientWidth * dpr)), h = Math.max(1, Math.round(canvas.clientHeight * dpr));
      if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
      gl.viewport(0, 0, w, h);
      gl.clearColor(11 / 255, 14 / 255, 19 / 255, 1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      gl.enable(gl.DEPTH_TEST);
      const { eye, at } = this.eye();
      const dist = this.cam.dist;
      const proj = M.perspective(Math.PI / 3.2, w / h, Math.max(0.01, dist / 100), dist * 20 + 10);
      const mvp = M.mul(proj, M.lookAt(eye, at, [0, -1, 0]));
      const model = this.after ? this.model.after : this.model.before;
      gl.useProgram(this.points);
      const P = (n) => gl.getUniformLocation(this.points, n);
      gl.uniformMatrix4fv(P("u_mvp"), false, mvp);
      gl.uniform1f(P("u_size"), Math.max(1.5, 2 * dpr));
      const posLoc = gl.getAttribLocation(this.points, "a_pos");
      gl.enableVertexAttribArray(posLoc);
      const limit = this.moving ? this.motionCount : Infinity;
      this.lastDrawn = 0;
      const drawCloud = (buf, all, color, m) => {
        const count = Math.min(all, limit);
        if (!count) return;
        this.lastDrawn += count;
        gl.bindBuffer(gl.ARRAY_BUFFER, buf);
        gl.vertexAttribPointer(posLoc, 3, gl.FLOAT, false, 0, 0);
        gl.uniformMatrix4fv(P("u_model"), false, m);
        gl.uniform3fv(P("u_color"), color);
        gl.drawArrays(gl.POINTS, 0, count);
      };
      drawCloud(this.buf.tgt, this.count.tgt, TGT, M.identity());
      drawCloud(this.buf.src, this.count.src, SRC, model);
      const nLines = Math.min(this.linesShown, this.count.corr);
      if (nLines > 0) {
        gl.useProgram(this.lines);
        const L = (n) => gl.getUniformLocation(this.lines, n);
        gl.uniformMatrix4fv(L("u_mvp"), false, mvp);
        gl.uniformMatrix4fv(L("u_model"), false, model);
        gl.uniform3fv(L("u_color"), CORR);
        const lp = gl.getAttribLocation(this.lines, "a_pos"), ls = gl.getAttribLocation(this.lines, "a_side");
        gl.enableVertexAttribArray(lp); gl.enableVertexAttribArray(ls);
        gl.bindBuffer(gl.ARRAY_BUFFER, this.buf.corr); gl.vertexAttribPointer(lp, 3, gl.FLOAT, false, 0, 0);
        gl.bindBuffer(gl.ARRAY_BUFFER, this.buf.side); gl.vertexAttribPointer(ls, 1, gl.FLOAT, false, 0, 0);
        // On top of the points: after a good alignment the lines are short.
        gl.disable(gl.DEPTH_TEST);
        gl.drawArrays(gl.LINES, 0, nLines * 2);
        gl.disableVertexAttribArray(ls);
      }
      // While moving, wait for the GPU so frame intervals measure the real cost.
      if (this.moving) gl.finish();
      this.framesDrawn++;
      // A frame is on screen at the next animation frame.
      if (this.onFirstFrame && this.lastDrawn > 0) {
        const cb = this.onFirstFrame;
        this.onFirstFrame = null;
        requestAnimationFrame((ts) => cb(ts));
      }
      if (this.onFullFrame && !this.moving && this.lastDrawn > 0) {
        const cb = this.onFullFrame;
        this.onFullFrame = null;
        requestAnimationFrame((ts) => cb(ts));
      }
    }

    orbit(dx, dy) {
      this.cam.yaw += dx;
      this.cam.pitch = Math.max(-1.5, Math.min(1.5, this.cam.pitch + dy));
      this.moved();
    }

    zoom(f) { this.cam.dist = Math.max(0.05, Math.min(500, this.cam.dist * f)); this.moved(); }

    pan(dx, dy) {
      // Move the orbit centre in the view plane, scaled by the distance.
      const { eye, at } = this.eye();
      const fwd = norm(sub(at, eye)), right = norm(cross(fwd, [0, -1, 0])), up = cross(right, fwd);
      const s = this.cam.dist;
      for (let k = 0; k < 3; k++) this.cam.pan[k] += (-dx * right[k] + dy * up[k]) * s;
      this.moved();
    }

    bindInput() {
      const c = this.canvas;
      let drag = null;
      const pointers = new Map();
      c.addEventListener("contextmenu", (e) => e.preventDefault());
      c.addEventListener("pointerdown", (e) => {
        c.setPointerCapture(e.pointerId);
        pointers.set(e.pointerId, { x: e.clientX, y: e.clientY });
        drag = { x: e.clientX, y: e.clientY, pan: e.button === 2 || e.shiftKey || e.button === 1 };
      });
      c.addEventListener("pointermove", (e) => {
        if (!drag || !pointers.has(e.pointerId)) return;
        const prev = pointers.get(e.pointerId);
        const dx = e.clientX - prev.x, dy = e.clientY - prev.y;
        pointers.set(e.pointerId, { x: e.clientX, y: e.clientY });
        const h = c.clientHeight || 1;
        if (pointers.size >= 2) {
          // Two fingers: pinch zooms, moving together pans.
          const [a, b] = [...pointers.values()];
          const d = Math.hypot(a.x - b.x, a.y - b.y);
          if (drag.pinch) this.zoom(drag.pinch / Math.max(1, d));
          drag.pinch = d;
          this.pan(dx / h / 2, dy / h / 2);
        } else if (drag.pan) this.pan(dx / h, dy / h);
        else this.orbit(dx / h * 3, dy / h * 3);
      });
      const up = (e) => { pointers.delete(e.pointerId); if (!pointers.size) drag = null; else if (drag) drag.pinch = null; };
      c.addEventListener("pointerup", up);
      c.addEventListener("pointercancel", up);
      c.addEventListener("wheel", (e) => { e.preventDefault(); this.zoom(Math.exp(e.deltaY * 0.001)); }, { passive: false });
      c.addEventListener("keydown", (e) => {
        const k = e.key, step = 0.08;
        const handled = true;
        if (k === "ArrowLeft") e.shiftKey ? this.pan(-step, 0) : this.orbit(-step, 0);
        else if (k === "ArrowRight") e.shiftKey ? this.pan(step, 0) : this.orbit(step, 0);
        else if (k === "ArrowUp") e.shiftKey ? this.pan(0, -step) : this.orbit(0, -step);
        else if (k === "ArrowDown") e.shiftKey ? this.pan(0, step) : this.orbit(0, step);
        else if (k === "+" || k === "=") this.zoom(0.9);
        else if (k === "-" || k === "_") this.zoom(1.1);
        else if (k === "r" || k === "R") this.resetView();
        else if ((k === "b" || k === "B") && this.onToggle) this.onToggle();
        else return;
        if (handled) e.preventDefault();
      });
    }

    /// Orbit continuously for `ms` milliseconds as a dragging user would (one orbit step per
    /// animation frame, the motion prefix adapting); frames per second from the
    /// requestAnimationFrame timestamps, and the points drawn per frame (for the browser test).
    benchOrbit(ms) {
      return new Promise((resolve) => {
        const stamps = [], drawn = [];
        const tick = (ts) => {
          stamps.push(ts);
          this.orbit(0.02, 0);
          drawn.push(this.lastDrawn || 0);
          if (ts - stamps[0] < ms) requestAnimationFrame(tick);
          else {
            const span = (stamps[stamps.length - 1] - stamps[0]) / 1000;
            const mean = drawn.reduce((a, b) => a + b, 0) / Math.max(1, drawn.length);
            resolve({ frames: stamps.length - 1, seconds: span, fps: (stamps.length - 1) / span,
                      pointsPerFrame: Math.round(mean), pointsAtRest: this.count.src + this.count.tgt });
          }
        };
        requestAnimationFrame(tick);
      });
    }
  }

  window.GpcrViewer = { CloudViewer, parsePly, splitAligned, thin, matrix: M };
})();
