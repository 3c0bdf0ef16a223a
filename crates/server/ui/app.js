// gpcr's page: upload, options, live progress over SSE, results, the jobs of this tab.
// Talks only to the server that served it; every request carries the bearer token when the
// server asked for one.
"use strict";

(function () {
  const $ = (sel, root) => (root || document).querySelector(sel);
  const $$ = (sel, root) => [...(root || document).querySelectorAll(sel)];
  const store = window.sessionStorage;
  const KEY = { token: "gpcr.token", jobs: "gpcr.jobs", current: "gpcr.current" };
  const STAGES = ["downsample", "normals", "features", "matching", "estimation", "refinement", "total"];
  const TERMINAL = new Set(["succeeded", "failed", "canceled"]);

  const state = {
    caps: null,
    pairs: [], // [{source, target, source_color, target_color}] File objects per pair
    streams: new Map(), // job id -> AbortController
    viewer: null,
    current: null, // the job view shown in the result panel
    sample: null, // the sample pair's info when the form holds it
    objectUrls: [],
  };
  window.gpcrPerf = {};

  // ---------- API access ----------

  class ApiError extends Error {
    constructor(status, code, message, details, retryAfter) {
      super(message);
      Object.assign(this, { status, code, details: details || {}, retryAfter });
    }
  }

  let tokenWaiter = null;
  function askToken(reason) {
    if (!tokenWaiter) {
      tokenWaiter = new Promise((resolve) => {
        const dlg = $("#token-dialog");
        $("#token-error").textContent = reason || "";
        $("#token-input").value = "";
        const done = (ok) => { tokenWaiter = null; resolve(ok); };
        $("#token-form").onsubmit = (e) => {
          e.preventDefault();
          const t = $("#token-input").value.trim();
          if (!t) { $("#token-error").textContent = "Enter the token."; return; }
          store.setItem(KEY.token, t);
          dlg.close();
          $("#token-button").hidden = false;
          done(true);
        };
        $("#token-cancel").onclick = () => { dlg.close(); done(false); };
        dlg.showModal();
        $("#token-input").focus();
      });
    }
    return tokenWaiter;
  }

  /// fetch with the token; a 401 asks for the token (once per failure) and retries.
  async function api(path, opts, retried) {
    const o = Object.assign({}, opts || {});
    o.headers = Object.assign({}, o.headers || {});
    const token = store.getItem(KEY.token);
    if (token) o.headers.Authorization = "Bearer " + token;
    let resp;
    try {
      resp = await fetch(path, o);
    } catch (e) {
      if (e.name === "AbortError") throw e;
      throw new ApiError(0, "network", "the server did not answer: " + e.message, { url: path });
    }
    if (resp.status === 401 && !retried) {
      const ok = await askToken(token ? "That token was refused; enter the right one." : "");
      if (ok) return api(path, opts, true);
    }
    if (!resp.ok) throw await errorOf(resp);
    return resp;
  }

  async function errorOf(resp) {
    let body = null;
    const text = await resp.text().catch(() => "");
    try { body = JSON.parse(text); } catch (_) { /* not JSON */ }
    const e = body && body.error;
    const retry = resp.headers.get("Retry-After");
    if (e) return new ApiError(resp.status, e.code, e.message, e.details, retry);
    return new ApiError(resp.status, "http_" + resp.status, text || resp.statusText, {}, retry);
  }

  async function apiJson(path, opts) { return (await api(path, opts)).json(); }

  // ---------- errors ----------

  function showError(err, context) {
    const box = $("#error");
    box.replaceChildren();
    const h = document.createElement("h3");
    const code = err.code || "error";
    h.textContent = (context ? context + ": " : "") + code + (err.status ? " (HTTP " + err.status + ")" : "");
    const p = document.createElement("p");
    p.className = "message";
    p.textContent = err.message || String(err);
    box.append(h, p);
    const details = Object.entries(err.details || {});
    if (err.retryAfter) details.push(["retry after", err.retryAfter + " s"]);
    if (details.length) {
      const dl = document.createElement("dl");
      for (const [k, v] of details) {
        const dt = document.createElement("dt"), dd = document.createElement("dd");
        dt.textContent = k;
        dd.textContent = typeof v === "string" ? v : JSON.stringify(v);
        dl.append(dt, dd);
      }
      box.append(dl);
    }
    box.dataset.code = code;
    box.hidden = false;
    // Mark the upload box an error names, when it names one.
    const part = (err.details && (err.details.part || err.details.file)) || "";
    $$(".drop").forEach((d) => d.classList.remove("bad"));
    const m = /^(source|target)(_color)?(?:_(\d+))?$/.exec(part);
    if (m) {
      const pair = $$(".pair")[m[3] ? +m[3] : 0];
      const slot = pair && $(`.drop[data-slot="${m[1]}${m[2] || ""}"]`, pair);
      if (slot) slot.classList.add("bad");
    }
  }
  function clearError() { $("#error").hidden = true; $$(".drop").forEach((d) => d.classList.remove("bad")); }

  // ---------- pairs (file picker and drag-and-drop) ----------

  function addPair() {
    const idx = state.pairs.length;
    state.pairs.push({});
    const node = $("#pair-template").content.firstElementChild.cloneNode(true);
    // Listeners find their pair's place when they fire: removing a pair renumbers the rest.
    const at = () => $$(".pair").indexOf(node);
    for (const input of $$("input.file", node)) {
      input.addEventListener("change", () => setFile(at(), input.dataset.slot, input.files[0] || null));
    }
    for (const drop of $$(".drop", node)) {
      drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
      drop.addEventListener("dragleave", () => drop.classList.remove("over"));
      drop.addEventListener("drop", (e) => {
        e.preventDefault();
        e.stopPropagation();
        drop.classList.remove("over");
        const files = [...e.dataTransfer.files];
        if (files.length >= 2 && (drop.dataset.slot === "source" || drop.dataset.slot === "target")) {
          setFile(at(), "source", files[0]);
          setFile(at(), "target", files[1]);
        } else if (files.length) setFile(at(), drop.dataset.slot, files[0]);
      });
    }
    $(".remove-pair", node).hidden = idx === 0;
    $(".remove-pair", node).addEventListener("click", () => removePair(node));
    $("#pairs").append(node);
    renumber();
    return idx;
  }

  function removePair(node) {
    state.pairs.splice($$(".pair").indexOf(node), 1);
    node.remove();
    renumber();
  }

  function renumber() {
    $$(".pair").forEach((p, i) => {
      $(".pair-no", p).textContent = String(i + 1);
      for (const input of $$("input.file", p)) input.id = `pair${i}-${input.dataset.slot}`;
    });
  }

  function setFile(idx, slot, file) {
    state.pairs[idx][slot] = file;
    if (slot === "source" || slot === "target") state.sample = null;
    const pair = $$(".pair")[idx];
    const drop = $(`.drop[data-slot="${slot}"]`, pair);
    $(".file-name", drop).textContent = file ? `${file.name} (${fmtBytes(file.size)})` : "none chosen — drop a file here";
    drop.classList.toggle("filled", !!file);
    if (file && slot.endsWith("_color")) $(".colors", pair).open = true;
  }

  function fmtBytes(n) {
    if (n < 1024) return n + " B";
    if (n < 1024 * 1024) return (n / 1024).toFixed(1) + " KiB";
    return (n / 1024 / 1024).toFixed(1) + " MiB";
  }

  // Dropping files anywhere on a pair (not on a box) fills its empty slots in order.
  document.addEventListener("dragover", (e) => e.preventDefault());
  document.addEventListener("drop", (e) => {
    e.preventDefault();
    const pairNode = e.target.closest && e.target.closest(".pair");
    const idx = pairNode ? $$(".pair").indexOf(pairNode) : 0;
    const files = [...(e.dataTransfer ? e.dataTransfer.files : [])];
    for (const f of files) {
      const slot = ["source", "target"].find((s) => !state.pairs[idx][s]);
      if (!slot) break;
      setFile(idx, slot, f);
    }
  });

  // ---------- options ----------

  function num(id) {
    const v = $(id).value.trim();
    return v === "" ? undefined : Number(v);
  }

  function options() {
    const o = {};
    const k = ["#opt-fx", "#opt-fy", "#opt-cx", "#opt-cy"].map(num);
    const given = k.filter((v) => v !== undefined).length;
    if (given === 4) o.intrinsics = k;
    else if (given) throw new ApiError(0, "validation_failed", "intrinsics: give all four numbers (fx, fy, cx, cy) or none", { field: "intrinsics" });
    const set = (key, v) => { if (v !== undefined && v !== "" && !(typeof v === "number" && Number.isNaN(v))) o[key] = v; };
    set("depth_scale", num("#opt-depth-scale"));
    set("voxel", num("#opt-voxel"));
    set("seed", num("#opt-seed"));
    set("method", $("#opt-method").value);
    set("refine", $("#opt-refine").value);
    set("image_source", $("#opt-image-source").value);
    const feats = $$('input[name=feature]:checked').map((c) => c.value);
    if (feats.length) o.image_features = feats;
    if (state.caps && state.caps.generation) {
      const g = $("#opt-generation").value;
      if (g) o.generation = g === "true";
      set("steps", num("#opt-steps"));
      set("guidance_scale", num("#opt-guidance"));
      set("controlnet_scale", num("#opt-controlnet-scale"));
      set("scheduler", $("#opt-scheduler").value);
      set("prompt", $("#opt-prompt").value.trim());
      set("negative_prompt", $("#opt-negative-prompt").value.trim());
    }
    return o;
  }

  function corrCount() {
    const n = parseInt($("#opt-corr").value, 10);
    return Number.isFinite(n) && n >= 0 ? Math.min(n, 1000) : 100;
  }

  // ---------- submit ----------

  async function submit(e) {
    if (e) e.preventDefault();
    clearError();
    let opts;
    try { opts = options(); } catch (err) { showError(err, "options"); return; }
    const pairs = state.pairs.map((p, i) => ({ p, i })).filter(({ p }) => p.source || p.target || p.source_color || p.target_color);
    const form = new FormData();
    const batch = pairs.length > 1;
    const list = pairs.length ? pairs : [{ p: {}, i: 0 }];
    list.forEach(({ p }, k) => {
      const suffix = batch ? "_" + k : "";
      for (const slot of ["source", "target", "source_color", "target_color"]) {
        if (p[slot]) form.append(slot + suffix, p[slot], p[slot].name);
      }
    });
    form.append("options", JSON.stringify(opts));
    const btn = $("#submit");
    btn.disabled = true;
    btn.textContent = "Uploading…";
    const sample = state.sample;
    try {
      if (batch) {
        const b = await apiJson("/v1/batches", { method: "POST", body: form });
        b.jobs.forEach((id, k) => track(id, names(list[k].p), { batch: b.id, show: k === 0, sample: null }));
      } else {
        const v = await apiJson(`/v1/registrations?correspondences=${corrCount()}`, { method: "POST", body: form });
        track(v.id, names(list[0].p), { show: true, sample, view: v });
      }
    } catch (err) {
      showError(err, "upload");
    } finally {
      btn.disabled = false;
      btn.textContent = "Register";
    }
  }

  function names(p) { return [p.source ? p.source.name : "?", p.target ? p.target.name : "?"]; }

  // ---------- the jobs of this tab ----------

  function jobs() { try { return JSON.parse(store.getItem(KEY.jobs) || "[]"); } catch (_) { return []; } }
  function saveJobs(list) { store.setItem(KEY.jobs, JSON.stringify(list.slice(-50))); renderJobs(); }
  function upsertJob(entry) {
    const list = jobs();
    const i = list.findIndex((j) => j.id === entry.id);
    if (i >= 0) list[i] = Object.assign(list[i], entry); else list.push(entry);
    saveJobs(list);
  }

  function renderJobs() {
    const tbody = $("#jobs tbody");
    tbody.replaceChildren();
    const list = jobs().slice().reverse();
    if (!list.length) {
      const tr = document.createElement("tr");
      const td = document.createElement("td");
      td.colSpan = 4; td.className = "muted"; td.textContent = "No jobs yet.";
      tr.append(td); tbody.append(tr);
      return;
    }
    for (const j of list) {
      const tr = document.createElement("tr");
      tr.dataset.job = j.id;
      const id = document.createElement("td"); id.textContent = j.id.slice(0, 8); id.title = j.id;
      const cl = document.createElement("td"); cl.textContent = (j.names || []).join(" → ") + (j.batch ? " (batch)" : "");
      const st = document.createElement("td"); st.textContent = j.status; st.className = "status-" + j.status;
      const act = document.createElement("td");
      const open = document.createElement("button");
      open.type = "button"; open.className = "link"; open.textContent = "Show";
      open.setAttribute("aria-label", "Show job " + j.id.slice(0, 8));
      open.addEventListener("click", () => openJob(j.id));
      act.append(open);
      tr.append(id, cl, st, act);
      tbody.append(tr);
    }
  }

  async function openJob(id) {
    clearError();
    try {
      const v = await apiJson(`/v1/registrations/${id}?correspondences=${corrCount()}`);
      upsertJob({ id, status: v.status });
      if (TERMINAL.has(v.status)) showResult(v, jobs().find((j) => j.id === id));
      else track(id, (jobs().find((j) => j.id === id) || {}).names || ["?", "?"], { show: true });
    } catch (err) {
      if (err.code === "expired" || err.code === "not_found") upsertJob({ id, status: err.code === "expired" ? "expired" : "unknown" });
      showError(err, "job " + id.slice(0, 8));
    }
  }

  // ---------- progress over Server-Sent Events ----------

  function progressCard(id, nameList) {
    let card = $(`.job-progress[data-job="${id}"]`);
    if (card) return card;
    card = document.createElement("div");
    card.className = "job-progress";
    card.dataset.job = id;
    card.innerHTML = `<div class="line"><strong class="title"></strong><span class="state" aria-live="polite"></span></div>
      <progress max="100" value="0"></progress>
      <div class="line"><span class="detail muted small"></span><button type="button" class="cancel">Cancel</button></div>`;
    $(".title", card).textContent = `${nameList[0]} → ${nameList[1]}`;
    $("progress", card).setAttribute("aria-label", "progress of job " + id.slice(0, 8));
    $(".cancel", card).addEventListener("click", () => cancel(id));
    $("#progress-list").prepend(card);
    $("#progress-panel").hidden = false;
    return card;
  }

  function updateCard(card, v) {
    const p = v.progress || {};
    $("progress", card).value = Math.round(p.percent || 0);
    $(".state", card).textContent = v.status + (v.status === "running" || v.status === "queued" ? ` · ${p.stage} · ${Math.round(p.percent || 0)}%` : "");
    $(".state", card).className = "state status-" + v.status;
    const bits = [];
    if (p.queue_position !== undefined && v.status === "queued") bits.push(p.queue_position === 0 ? "next in the queue" : `${p.queue_position} job(s) ahead in the queue`);
    if (p.stage === "generating") bits.push(`denoising step ${p.step} of ${p.total}`);
    else if (p.total) bits.push(`stage ${p.step} of ${p.total}`);
    if (v.running_seconds) bits.push(`${v.running_seconds.toFixed(1)} s running`);
    if (v.error) bits.push(`${v.error.code}: ${v.error.message}`);
    $(".detail", card).textContent = bits.join(" · ");
    $(".cancel", card).hidden = TERMINAL.has(v.status);
    card.dataset.status = v.status;
  }

  function track(id, nameList, opts) {
    opts = opts || {};
    const entry = { id, names: nameList, status: (opts.view && opts.view.status) || "queued" };
    if (opts.batch) entry.batch = opts.batch;
    if (opts.sample) entry.sample = opts.sample;
    const known = jobs().find((j) => j.id === id);
    if (known && !opts.view) entry.status = known.status;
    upsertJob(entry);
    if (opts.show) store.setItem(KEY.current, id);
    const card = progressCard(id, nameList);
    if (opts.view) updateCard(card, opts.view);
    if (state.streams.has(id)) return;
    const ctl = new AbortController();
    state.streams.set(id, ctl);
    follow(id, card, ctl).finally(() => state.streams.delete(id));
  }

  async function follow(id, card, ctl) {
    let last = null;
    for (let attempt = 0; attempt < 3 && !(last && TERMINAL.has(last.status)); attempt++) {
      try {
        const resp = await api(`/v1/registrations/${id}/events`, { headers: { Accept: "text/event-stream" }, signal: ctl.signal });
        await readEvents(resp, (type, data) => {
          let v;
          try { v = JSON.parse(data); } catch (_) { return; }
          if (type === "done") window.gpcrPerf.resultAt = performance.now();
          last = v;
          updateCard(card, v);
          upsertJob({ id, status: v.status });
        });
      } catch (err) {
        if (err.name === "AbortError") return;
        if (err.code === "expired" || err.code === "not_found") { upsertJob({ id, status: err.code === "expired" ? "expired" : "unknown" }); showError(err, "job " + id.slice(0, 8)); return; }
        await new Promise((r) => setTimeout(r, 1000));
      }
    }
    if (!last || !TERMINAL.has(last.status)) {
      try { last = await apiJson(`/v1/registrations/${id}?correspondences=0`); updateCard(card, last); upsertJob({ id, status: last.status }); } catch (err) { showError(err, "job " + id.slice(0, 8)); return; }
    }
    if (TERMINAL.has(last.status) && store.getItem(KEY.current) === id) {
      try {
        // The clouds and the full view (with correspondences) at the same time.
        const ply = last.links.aligned_ply ? fetchPly(last.links.aligned_ply) : null;
        const full = last.status === "succeeded" ? await apiJson(`/v1/registrations/${id}?correspondences=${corrCount()}`) : last;
        await showResult(full, jobs().find((j) => j.id === id), ply);
      } catch (err) { showError(err, "result"); }
    }
  }

  /// Read a text/event-stream body: calls onEvent(type, data) per event.
  async function readEvents(resp, onEvent) {
    const reader = resp.body.getReader();
    const dec = new TextDecoder();
    let buf = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) break;
      buf += dec.decode(value, { stream: true }).replace(/\r\n/g, "\n");
      let i;
      while ((i = buf.indexOf("\n\n")) >= 0) {
        const chunk = buf.slice(0, i);
        buf = buf.slice(i + 2);
        let type = "message"; const data = [];
        for (const line of chunk.split("\n")) {
          if (line.startsWith(":")) continue;
          const c = line.indexOf(":");
          const field = c < 0 ? line : line.slice(0, c);
          const val = c < 0 ? "" : line.slice(c + 1).replace(/^ /, "");
          if (field === "event") type = val; else if (field === "data") data.push(val);
        }
        if (data.length) onEvent(type, data.join("\n"));
      }
    }
  }

  async function cancel(id) {
    try {
      const v = await apiJson(`/v1/registrations/${id}`, { method: "DELETE" });
      upsertJob({ id, status: v.status });
      const card = $(`.job-progress[data-job="${id}"]`);
      if (card) updateCard(card, v);
    } catch (err) { showError(err, "cancel"); }
  }

  // ---------- results ----------

  function fmt(v, digits) { return typeof v === "number" ? v.toFixed(digits === undefined ? 4 : digits) : String(v); }

  function rowsText(t) { return t.map((r) => r.map((v) => (v >= 0 ? " " : "") + v.toFixed(6)).join("  ")).join("\n"); }

  function poseError(t, gt) {
    // Rotation angle of R_gt^T R and translation distance.
    let tr = 0;
    for (let i = 0; i < 3; i++) for (let k = 0; k < 3; k++) tr += gt[k][i] * t[k][i];
    const deg = Math.acos(Math.max(-1, Math.min(1, (tr - 1) / 2))) * 180 / Math.PI;
    const m = Math.hypot(t[0][3] - gt[0][3], t[1][3] - gt[1][3], t[2][3] - gt[2][3]);
    return { deg, m };
  }

  function fetchPly(url) {
    const t0 = performance.now();
    const p = api(url).then((r) => r.arrayBuffer()).then((buf) => ({ buf, t0, t1: performance.now() }));
    p.catch(() => {}); // reported where it is awaited
    return p;
  }

  async function showResult(v, entry, ply) {
    state.current = v;
    for (const u of state.objectUrls) URL.revokeObjectURL(u);
    state.objectUrls = [];
    const panel = $("#result-panel");
    panel.dataset.ready = "";
    panel.hidden = false;
    panel.dataset.job = v.id;
    panel.dataset.status = v.status;
    $("#raw-json").textContent = JSON.stringify(v, null, 2);
    const verdict = $("#verdict");
    const r = v.result;
    if (v.status !== "succeeded" || !r) {
      verdict.className = "verdict bad";
      verdict.textContent = `Job ${v.status}`;
      if (v.error) {
        const why = document.createElement("span"); why.className = "why";
        why.textContent = `${v.error.code}: ${v.error.message}`;
        verdict.append(why);
        showError(Object.assign(new ApiError(0, v.error.code, v.error.message, v.error.details)), "job " + v.id.slice(0, 8));
      }
      $("#transform").textContent = "";
      $("#metrics").replaceChildren();
      $("#timings tbody").replaceChildren();
      panel.dataset.ready = "1";
      return;
    }
    verdict.className = "verdict " + (r.success ? "ok" : "bad");
    verdict.textContent = r.success ? "✓ Trusted: the alignment passed every check" : "✗ Not trusted";
    const why = document.createElement("span"); why.className = "why";
    why.textContent = r.success ? `${r.inliers} inliers, fitness ${fmt(r.fitness, 3)}, RMSE ${fmt(r.inlier_rmse * 100, 2)} cm` : (r.reason || "no reason given");
    verdict.append(why);
    $("#transform").textContent = rowsText(r.transform);
    $("#transform").dataset.rows = JSON.stringify(r.transform);
    const dl = $("#metrics");
    dl.replaceChildren();
    const add = (k, val) => { const dt = document.createElement("dt"), dd = document.createElement("dd"); dt.textContent = k; dd.textContent = val; dl.append(dt, dd); };
    add("inliers", `${r.inliers} of ${r.putative_correspondences} putative (ratio ${fmt(r.inlier_ratio, 3)})`);
    add("fitness", fmt(r.fitness, 4));
    add("inlier RMSE", `${fmt(r.inlier_rmse, 4)} m`);
    add("estimator", String(r.estimator));
    add("winning match set", r.fusion ? `${r.fusion.winner}${r.fusion.fallback_applied ? " (fallback)" : ""}` : String(r.match_set));
    if (r.fusion && r.fusion.why) add("why", r.fusion.why);
    if (r.voxel) add("voxel", `${fmt(r.voxel.voxel, 3)} m (${r.voxel.source === "auto" ? "chosen automatically" : "given"})`);
    add("points", `source ${r.source.points} (${r.source.downsampled} after voxel), target ${r.target.points} (${r.target.downsampled})`);
    if (v.generation) add("generation", v.generation.ran ? `ran (seed ${v.generation.seed}, batch of ${v.generation.batch_size}, ${fmt(v.generation.seconds, 1)} s)` : `did not run${v.generation.reason ? ": " + v.generation.reason : ""}`);
    const sample = entry && entry.sample;
    if (sample && sample.transform) {
      const e = poseError(r.transform, sample.transform);
      add("vs ground truth", `${e.deg.toFixed(2)}° rotation, ${(e.m * 100).toFixed(1)} cm translation (sample pair)`);
    }
    const tb = $("#timings tbody");
    tb.replaceChildren();
    for (const s of STAGES) {
      if (r.timings[s] === undefined) continue;
      const tr = document.createElement("tr");
      const a = document.createElement("td"), b = document.createElement("td");
      a.textContent = s; b.textContent = fmt(r.timings[s], 3); b.className = "num";
      if (s === "total") tr.style.fontWeight = "600";
      tr.append(a, b); tb.append(tr);
    }
    const json = new Blob([JSON.stringify(v, null, 2)], { type: "application/json" });
    const ju = URL.createObjectURL(json); state.objectUrls.push(ju);
    $("#dl-json").href = ju;
    $("#dl-json").download = `gpcr-${v.id.slice(0, 8)}.json`;
    const corr = r.correspondences || [];
    $("#corr-count").max = String(corr.length);
    $("#corr-count").value = String(Math.min(50, corr.length));
    $("#corr-count-out").textContent = $("#corr-count").value;
    await Promise.all([showImages(v), showClouds(v, r, ply)]);
    panel.dataset.ready = "1";
  }

  async function showImages(v) {
    const box = $("#gen-images");
    const grid = $(".images", box);
    grid.replaceChildren();
    const names = ["condition", "source", "target", "canvas"].filter((n) => v.links.images[n]);
    box.hidden = !(v.generation && v.generation.ran && names.length);
    if (box.hidden) return;
    for (const n of names) {
      const fig = document.createElement("figure");
      const img = document.createElement("img");
      img.alt = `generated ${n} image`;
      const cap = document.createElement("figcaption"); cap.textContent = n;
      fig.append(img, cap); grid.append(fig);
      try {
        const blob = await (await api(v.links.images[n])).blob();
        const u = URL.createObjectURL(blob); state.objectUrls.push(u); img.src = u;
      } catch (err) { cap.textContent = `${n}: ${err.code} ${err.message}`; }
    }
  }

  async function showClouds(v, r, plyPromise) {
    const note = $("#viewer-note");
    if (!state.viewer) {
      try {
        state.viewer = new window.GpcrViewer.CloudViewer($("#viewer"));
        state.viewer.onToggle = () => setAfter(!state.viewer.after);
      } catch (err) { note.textContent = "No 3D view: " + err.message; return; }
    }
    if (!v.links.aligned_ply) { note.textContent = "No clouds for this job."; return; }
    const perf = window.gpcrPerf;
    note.textContent = "Loading the clouds…";
    const { buf, t0, t1 } = await (plyPromise || fetchPly(v.links.aligned_ply));
    const ply = window.GpcrViewer.parsePly(buf);
    const split = window.GpcrViewer.splitAligned(ply);
    const t2 = performance.now();
    const u = URL.createObjectURL(new Blob([buf], { type: "application/octet-stream" }));
    state.objectUrls.push(u);
    $("#dl-ply").href = u;
    $("#dl-ply").download = `aligned-${v.id.slice(0, 8)}.ply`;
    const viewer = state.viewer;
    const ns = split.source.length / 3, nt = split.target.length / 3;
    const firstFrame = new Promise((resolve) => { viewer.onFirstFrame = resolve; });
    const fullFrame = new Promise((resolve) => { viewer.onFullFrame = resolve; });
    viewer.setPair(split.source, split.target, r.transform, r.correspondences || []);
    viewer.setLines(+$("#corr-count").value);
    setAfter(true);
    const shown = viewer.count.src + viewer.count.tgt;
    note.textContent = shown < ns + nt
      ? `Showing ${shown.toLocaleString()} of ${(ns + nt).toLocaleString()} points (thinned for display to at most ${viewer.maxPoints.toLocaleString()} per cloud); aligned.ply has them all.`
      : `Showing all ${shown.toLocaleString()} points.`;
    await firstFrame;
    const tf = performance.now();
    const previewPoints = viewer.lastDrawn;
    // The page never waits on the view for long (the full frame comes 200 ms after the last move).
    const full = await Promise.race([fullFrame.then(() => true), new Promise((r) => setTimeout(() => r(false), 5000))]);
    const tfull = full ? performance.now() : NaN;
    const from = perf.resultAt !== undefined ? perf.resultAt : t0;
    Object.assign(perf, {
      points: ns + nt, shown, previewPoints, plyBytes: buf.byteLength,
      fetchMs: t1 - t0, parseMs: t2 - t1, firstFrameAt: tf,
      resultToFirstFrameMs: tf - from, resultToFullFrameMs: tfull - from,
      job: v.id,
    });
    $("#viewer").dataset.frames = String(viewer.framesDrawn);
  }

  function setAfter(after) {
    if (state.viewer) state.viewer.setAfter(after);
    $("#show-after").setAttribute("aria-pressed", String(after));
    $("#show-before").setAttribute("aria-pressed", String(!after));
  }

  async function copy(text) {
    const status = $("#copy-status");
    try {
      await navigator.clipboard.writeText(text);
      status.textContent = "Copied.";
    } catch (_) {
      // No clipboard permission (plain http on another host): select the text instead.
      const sel = window.getSelection(), range = document.createRange();
      range.selectNodeContents($("#transform"));
      sel.removeAllRanges(); sel.addRange(range);
      status.textContent = "Selected: press Ctrl+C to copy.";
    }
  }

  // ---------- sample pair ----------

  async function trySample() {
    clearError();
    const btn = $("#sample-button");
    btn.disabled = true;
    try {
      const info = await (await api("/ui/sample/sample.json")).json();
      const get = async (n) => new File([await (await api("/ui/sample/" + n)).blob()], n, { type: "image/png" });
      const [s, t, sc, tc] = await Promise.all(["source.depth.png", "target.depth.png", "source.color.png", "target.color.png"].map(get));
      setFile(0, "source", s); setFile(0, "target", t); setFile(0, "source_color", sc); setFile(0, "target_color", tc);
      state.sample = info;
      [["#opt-fx", 0], ["#opt-fy", 1], ["#opt-cx", 2], ["#opt-cy", 3]].forEach(([id, i]) => { $(id).value = info.intrinsics[i]; });
      $("#opt-depth-scale").value = info.depth_scale;
      await submit();
    } catch (err) { showError(err, "sample pair"); }
    finally { btn.disabled = false; }
  }

  // ---------- start ----------

  // One checkbox per backend the server has, the ones it cannot run disabled with the reason
  // (weights not configured, no worker yet) as their tooltip.
  function showBackends(backends) {
    const box = $("#features-box");
    for (const l of $$("#features-box label")) l.remove();
    for (const b of backends) {
      const input = document.createElement("input");
      Object.assign(input, { type: "checkbox", name: "feature", value: b.name, disabled: !b.available });
      const label = document.createElement("label");
      label.append(input, " " + b.name);
      if (b.reason) label.title = b.reason;
      box.append(label);
    }
  }

  async function loadCaps() {
    try {
      const caps = await apiJson("/v1/models");
      state.caps = caps;
      const gen = caps.generation ? "generation on" : "generation off" + (caps.generation_reason ? ` (${caps.generation_reason})` : "");
      $("#server-status").textContent = `Connected · ${gen} · image features: ${caps.image_features.join(", ")}`;
      $("#generation-box").hidden = !caps.generation;
      showBackends(caps.backends || []);
      // The unset choices are whatever this server defaults to: say which, from the server.
      if (caps.defaults) {
        for (const name of ["method", "refine"]) {
          $(`#opt-${name} option[value=""]`).textContent = `default (${caps.defaults[name]})`;
        }
      }
    } catch (err) {
      $("#server-status").textContent = "Not connected: " + (err.code || "") + " " + err.message;
      if (err.status !== 401) showError(err, "server");
    }
  }

  function init() {
    addPair();
    $("#upload-form").addEventListener("submit", submit);
    $("#add-pair").addEventListener("click", addPair);
    $("#sample-button").addEventListener("click", trySample);
    $("#kinect-preset").addEventListener("click", () => {
      [["#opt-fx", 585], ["#opt-fy", 585], ["#opt-cx", 320], ["#opt-cy", 240], ["#opt-depth-scale", 1000]].forEach(([id, v]) => { $(id).value = v; });
    });
    $("#show-after").addEventListener("click", () => setAfter(true));
    $("#show-before").addEventListener("click", () => setAfter(false));
    $("#reset-view").addEventListener("click", () => state.viewer && state.viewer.resetView());
    $("#corr-count").addEventListener("input", (e) => { $("#corr-count-out").textContent = e.target.value; if (state.viewer) state.viewer.setLines(+e.target.value); });
    $("#copy-rows").addEventListener("click", () => state.current && state.current.result && copy(rowsText(state.current.result.transform)));
    $("#copy-json").addEventListener("click", () => state.current && state.current.result && copy(JSON.stringify(state.current.result.transform)));
    $("#clear-jobs").addEventListener("click", () => { store.removeItem(KEY.jobs); store.removeItem(KEY.current); renderJobs(); });
    $("#token-button").hidden = !store.getItem(KEY.token);
    $("#token-button").addEventListener("click", () => askToken("").then(loadCaps));
    renderJobs();
    loadCaps().then(() => {
      // After a reload: follow unfinished jobs again and show the last result.
      const cur = store.getItem(KEY.current);
      for (const j of jobs()) {
        if (!TERMINAL.has(j.status) && j.status !== "expired" && j.status !== "unknown") track(j.id, j.names || ["?", "?"], { batch: j.batch, show: j.id === cur, sample: j.sample });
      }
      const c = jobs().find((j) => j.id === cur);
      if (c && TERMINAL.has(c.status)) openJob(c.id);
    });
    window.gpcrApp = { state, submit, trySample, benchOrbit: (ms) => state.viewer.benchOrbit(ms) };
  }

  init();
})();
