// The a4d-edge discovery console: a little plain JavaScript, no build step (docs/console.md).
// Pages are server-rendered; this file adds the keyboard label loop, the fleet and live refresh.
"use strict";

const CSRF = (document.querySelector('meta[name="csrf"]') || {}).content || "";

async function post(url, body) {
  const t0 = performance.now();
  const r = await fetch(url, {
    method: "POST", credentials: "same-origin",
    headers: {"Content-Type": "application/json", "Accept": "application/json", "X-CSRF-Token": CSRF},
    body: JSON.stringify(body),
  });
  let data = null;
  try { data = await r.json(); } catch (e) { data = {error: "bad_reply", detail: String(e)}; }
  return {ok: r.ok, status: r.status, data: data, ms: performance.now() - t0};
}

function text(id, value) {
  const el = document.getElementById(id);
  if (el) el.textContent = value;
}

function median(xs) {
  if (!xs.length) return null;
  const s = xs.slice().sort((a, b) => a - b);
  const m = Math.floor(s.length / 2);
  return s.length % 2 ? s[m] : (s[m - 1] + s[m]) / 2;
}

// ---------------------------------------------------------------- label queue

function labelPage() {
  const img = document.getElementById("crop");
  const queue = [];          // items fetched, not shown yet
  const seen = new Set();    // keys answered or skipped in this tab (never asked again here)
  const history = [];        // [{kind: "label"|"skip", item, done: Promise<label_id|null>}], last 100
  let current = null;
  let shownAt = 0;
  let filling = null;
  let exhausted = false;
  // what the browser test reads: answers, how long each save took, how long a person looked
  const stats = window.a4dStats = {answered: 0, saved: 0, failed: 0, undone: 0, skipped: 0,
                                   save_ms: [], queue_ms: [], shown: 0, think_ms: [], errors: []};

  function key(it) { return it.crop_id + ":" + it.affordance; }

  function preload(it) { const im = new Image(); im.src = it.image; it._img = im; }

  let retryAt = 0;

  function fill() {
    if (filling || queue.length >= 6 || (exhausted && performance.now() < retryAt)) return filling;
    const exclude = Array.from(seen).slice(-300).concat(queue.map(key), current ? [key(current)] : []);
    const t0 = performance.now();
    filling = fetch("/api/queue?n=8&exclude=" + encodeURIComponent(exclude.join(",")),
                    {credentials: "same-origin", headers: {"Accept": "application/json"}})
      .then(r => r.ok ? r.json() : Promise.reject(new Error("queue: HTTP " + r.status)))
      .then(j => {
        stats.queue_ms.push(performance.now() - t0);
        const held = new Set(queue.map(key).concat(current ? [key(current)] : []));
        let added = 0;
        for (const it of j.items) {
          if (seen.has(key(it)) || held.has(key(it))) continue;
          preload(it);
          queue.push(it);
          held.add(key(it));
          added++;
        }
        exhausted = added === 0 && queue.length === 0;
        if (exhausted) {  // nothing new: look again in a few seconds, not in a loop
          retryAt = performance.now() + 3000;
          setTimeout(() => { if (!current) next(); }, 3100);
        }
      })
      .catch(e => {
        stats.errors.push(String(e));
        showError(String(e));
        exhausted = true;
        retryAt = performance.now() + 3000;
        setTimeout(() => { if (!current) next(); }, 3100);
      })
      .finally(() => { filling = null; if (!current && queue.length) next(); });
    return filling;
  }

  function showError(msg) {
    const s = document.getElementById("status");
    s.textContent = msg;
    s.className = "status error";
  }

  function fmtEta(it) {
    if (it.eta === null) return "no axis for " + it.affordance + " yet (the learner needs " + it.needed + " labels)";
    return it.eta.toFixed(3) + " (" + it.eta_source + ")";
  }

  function show(it) {
    document.getElementById("empty").hidden = true;
    img.hidden = false;
    img.src = it.image;
    img.dataset.key = key(it);
    text("question", it.question);
    text("definition", it.definition || "No fixed definition is stored for this name.");
    text("antonym", it.antonym);
    text("eta", fmtEta(it));
    text("uncertainty", it.eta === null ? "maximal (no model answers it)" :
         (it.uncertain ? "uncertain" : "confident") + " · |η − ½| = " + it.margin.toFixed(3));
    text("cropinfo", "#" + it.crop_id + " · " + it.robot + "/" + it.camera + " seq " + it.seq +
         (it.object_id !== null ? " · object " + it.object_id : "") + (it.detector_label ? " · " + it.detector_label : ""));
    text("task", it.task || "—");
    text("progress", it.have + " of " + it.needed + (it.need > 0 ? " (" + it.need + " more needed)" : ""));
    const ul = document.getElementById("answers");
    ul.textContent = "";
    if (!it.answers || !it.answers.length) {
      const li = document.createElement("li"); li.className = "muted"; li.textContent = "none"; ul.appendChild(li);
    } else {
      for (const a of it.answers) {
        const li = document.createElement("li");
        if (a.kind === "label") {
          li.textContent = a.oracle + ": " + a.affordance + " = " + (a.value ? "yes" : "no") + " (" + a.confidence + ")" +
                           (a.evidence ? " — " + a.evidence : "");
        } else {
          const yes = Object.keys(a.affordances).filter(k => a.affordances[k]);
          li.textContent = a.oracle + " proposed: " + (yes.join(", ") || "nothing") + (a.evidence ? " — " + a.evidence.slice(0, 160) : "");
        }
        ul.appendChild(li);
      }
    }
    shownAt = performance.now();
    stats.shown++;
    updateStatus();
  }

  function showEmpty() {
    img.hidden = true;
    img.dataset.key = "";
    document.getElementById("empty").hidden = false;
    text("question", "Nothing to label");
    for (const id of ["definition", "antonym", "eta", "uncertainty", "cropinfo", "task", "progress"]) text(id, "—");
    updateStatus();
  }

  function next() {
    current = queue.shift() || null;
    if (current) show(current); else if (exhausted) showEmpty();
    fill();
  }

  function updateStatus() {
    const m = median(stats.save_ms);
    const s = document.getElementById("status");
    s.className = "status";
    s.textContent = "answered " + stats.answered + " · saved " + stats.saved +
      (stats.failed ? " · failed " + stats.failed : "") + " · queue " + queue.length +
      (m !== null ? " · median save " + m.toFixed(0) + " ms" : "");
  }

  function answer(value) {
    if (!current) return;
    const it = current;
    seen.add(key(it));
    const think = performance.now() - shownAt;
    stats.think_ms.push(think);
    stats.answered++;
    next();  // straight to the next crop; the answer is saved meanwhile
    const done = post("/api/label", {crop_id: it.crop_id, affordance: it.affordance, value: value ? "y" : "n",
                                     think_ms: Math.round(think)})
      .then(r => {
        stats.save_ms.push(r.ms);
        if (!r.ok) {
          stats.failed++;
          stats.errors.push(r.status + " " + (r.data && r.data.detail));
          showError("not saved (" + r.status + "): " + (r.data && r.data.detail));
          return null;
        }
        stats.saved++;
        updateStatus();
        return r.data.label_id;
      });
    history.push({kind: "label", item: it, done: done});
    if (history.length > 100) history.shift();
  }

  function skip() {
    if (!current) return;
    seen.add(key(current));
    stats.skipped++;
    history.push({kind: "skip", item: current, done: Promise.resolve(null)});
    next();
  }

  async function undo() {
    const h = history.pop();
    if (!h) { showError("nothing to undo"); return; }
    if (h.kind === "label") {
      const id = await h.done;
      if (id !== null) {
        const r = await post("/api/undo", {label_id: id});
        if (!r.ok) { showError("undo failed (" + r.status + "): " + (r.data && r.data.detail)); return; }
        stats.undone++;
      }
    }
    seen.delete(key(h.item));
    if (current) queue.unshift(current);
    current = h.item;
    show(current);
  }

  const actions = {y: () => answer(true), n: () => answer(false), s: skip, u: undo};
  document.addEventListener("keydown", e => {
    if (e.ctrlKey || e.metaKey || e.altKey || e.repeat) return;
    if (e.target && /^(INPUT|TEXTAREA|SELECT)$/.test(e.target.tagName)) return;
    const f = actions[e.key.toLowerCase()];
    if (f) { e.preventDefault(); f(); }
  });
  for (const b of document.querySelectorAll("button[data-key]")) {
    b.addEventListener("click", () => actions[b.dataset.key]());
  }
  fill();
}

// ---------------------------------------------------------------- fleet refresh

function refresh(el, ms) {
  const url = el.dataset.refresh;
  async function tick() {
    try {
      const r = await fetch(url, {credentials: "same-origin"});
      if (r.ok) el.innerHTML = await r.text();  // server-rendered, autoescaped fragment
    } catch (e) { /* the next tick tries again */ }
    setTimeout(tick, ms);
  }
  setTimeout(tick, ms);
}

function bundlesPage() {
  const fleet = document.getElementById("fleet");
  if (fleet) refresh(fleet, 1000);
  for (const f of document.querySelectorAll("form[data-confirm]")) {
    f.addEventListener("submit", e => { if (!window.confirm(f.dataset.confirm)) e.preventDefault(); });
  }
}

// ---------------------------------------------------------------- live

function livePage() {
  const box = document.getElementById("cameras");
  const cards = new Map();
  function card(c) {
    const id = "cam-" + c.robot + "-" + c.camera;
    let fig = document.getElementById(id);
    if (!fig) {
      fig = document.createElement("figure");
      fig.className = "camera";
      fig.id = id;
      fig.appendChild(document.createElement("img"));
      fig.appendChild(document.createElement("figcaption"));
      box.appendChild(fig);
    }
    return fig;
  }
  function fmt(x, d) { return x === null || x === undefined ? "—" : Number(x).toFixed(d); }
  async function tick() {
    try {
      const r = await fetch("/api/live", {credentials: "same-origin", headers: {"Accept": "application/json"}});
      if (r.ok) {
        const j = await r.json();
        const none = document.getElementById("no-cameras");
        if (none && j.cameras.length) none.remove();
        for (const c of j.cameras) {
          const fig = card(c);
          const im = fig.querySelector("img");
          if (cards.get(fig.id) !== c.received_ns) {
            im.src = c.image;
            im.alt = c.robot + "/" + c.camera;
            cards.set(fig.id, c.received_ns);
          }
          const cap = fig.querySelector("figcaption");
          cap.textContent = "";
          const h = document.createElement("b"); h.textContent = c.robot + "/" + c.camera; cap.appendChild(h);
          const st = c.status || {};
          const lat = st.latency_ms || {};
          const lines = [
            "seq " + c.seq + " · " + c.age_s.toFixed(1) + " s ago · bundle v" + c.bundle.version + " · τ " + c.tau,
            "messages " + fmt(c.rate_hz, 1) + " Hz · robot in " + fmt(st.in_hz, 1) + " / out " + fmt(st.out_hz, 1) + " Hz",
            "frame " + fmt(c.timings_ms.total, 1) + " ms (inference " + fmt(c.timings_ms.inference, 1) +
              ") · robot p50 " + fmt(lat.p50, 1) + " / p99 " + fmt(lat.p99, 1) + " ms",
          ];
          for (const o of c.objects) {
            const likely = o.likely.map(x => x[0] + " " + x[1].toFixed(2)).join(", ");
            const unsure = o.uncertain.map(x => "? " + x[0] + " " + x[1].toFixed(2)).join(", ");
            lines.push("#" + (o.object_id === null ? "—" : o.object_id) + (o.detector_label ? " " + o.detector_label : "") +
                       ": " + (likely || "nothing likely") + (unsure ? " · " + unsure : ""));
          }
          for (const l of lines) { const d = document.createElement("div"); d.textContent = l; cap.appendChild(d); }
        }
      }
    } catch (e) { /* next tick */ }
    setTimeout(tick, 1000);
  }
  tick();
}

document.addEventListener("DOMContentLoaded", () => {
  const page = document.body.dataset.page;
  if (page === "label") labelPage();
  else if (page === "bundles") bundlesPage();
  else if (page === "live") livePage();
});
