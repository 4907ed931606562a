// The dashboard: a small static app over the service's REST API (no build step, no CDN).
// Everything the API returns is put into the page as text nodes (el() below), never as HTML.
"use strict";

const TOKEN_KEY = "caesar-token";
const TERMINAL = new Set(["succeeded", "failed", "cancelled"]);
const POLL_MS = { jobs: 1500, job: 1000, store: 0, stores: 0, runs: 5000, run: 5000 };
let timer = null;
let generation = 0; // bumped on every navigation, so a late answer never paints over a newer page

class AuthError extends Error {}

// -- helpers ---------------------------------------------------------------------------------------------------
function el(tag, attrs, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs || {})) {
    if (key === "onclick") node.addEventListener("click", value);
    else node.setAttribute(key, value);
  }
  for (const child of children.flat()) {
    if (child === null || child === undefined) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

function token() {
  return sessionStorage.getItem(TOKEN_KEY) || "";
}

function setAuthStatus(text, kind) {
  const status = document.getElementById("auth-status");
  status.textContent = text;
  status.className = kind || "";
}

async function api(path, options) {
  const headers = {};
  if (token()) headers.Authorization = `Bearer ${token()}`;
  const response = await fetch(path, { ...(options || {}), headers });
  if (response.status === 401) throw new AuthError("this service needs a token: enter it above");
  if (response.status === 403) throw new AuthError("wrong token (403): the service refused it");
  if (!response.ok) {
    let detail = response.statusText;
    try {
      detail = JSON.stringify((await response.json()).detail);
    } catch (_) {}
    throw new Error(`${response.status}: ${detail}`);
  }
  setAuthStatus(token() ? "token accepted" : "", "ok");
  return response;
}

const json = async (path, options) => (await api(path, options)).json();
const fmt = (value, digits = 2) => (value === null || value === undefined ? "-" : Number(value).toFixed(digits));
const pct = (value) => (value === null || value === undefined ? "-" : `${(100 * value).toFixed(1)} %`);
const when = (iso) => (iso ? new Date(iso).toLocaleString() : "-");
const seconds = (s) => (s === null || s === undefined ? "-" : s < 90 ? `${Math.round(s)} s` : `${(s / 60).toFixed(1)} min`);
const state = (name) => el("span", { class: `state state-${name}`, "data-state": name }, name);
const table = (head, rows, attrs) =>
  el("table", attrs || {}, el("tr", {}, head.map((h) => el("th", {}, h))), rows);
const cell = (value, numeric) => el("td", numeric ? { class: "num" } : {}, value);

function bar(parts, total) {
  const node = el("span", { class: "bar" });
  for (const [name, n] of parts) {
    if (total > 0 && n > 0) {
      const part = el("span", { class: name });
      part.style.width = `${(100 * n) / total}%`; // CSSOM, not a style attribute: the page's CSP forbids those
      node.append(part);
    }
  }
  return node;
}

// a small SVG line or bar plot; series: [{name, values, color}]
function plot(title, labels, series, options) {
  const W = 420, H = 210, L = 44, B = 36, T = 24, R = 10;
  const ns = "http://www.w3.org/2000/svg";
  const svg = document.createElementNS(ns, "svg");
  svg.setAttribute("class", "plot");
  svg.setAttribute("width", W);
  svg.setAttribute("height", H);
  const add = (tag, attrs, text) => {
    const node = document.createElementNS(ns, tag);
    for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
    if (text !== undefined) node.textContent = text;
    svg.append(node);
    return node;
  };
  const values = series.flatMap((s) => s.values).filter((v) => v !== null && Number.isFinite(v));
  const lo = options.min ?? Math.min(0, ...values);
  const hi = Math.max(options.max ?? -Infinity, ...values, lo + 1e-9);
  // lines: first and last label at the ends; bars: labels at the bin centres
  const x = options.bars
    ? (i) => L + ((W - L - R) * (i + 0.5)) / labels.length
    : (i) => L + ((W - L - R) * (labels.length === 1 ? 0.5 : i / (labels.length - 1)));
  const y = (v) => T + (H - T - B) * (1 - (v - lo) / (hi - lo));
  add("text", { x: L, y: 15, "font-size": 12, "font-weight": 600 }, title);
  add("line", { x1: L, y1: y(lo), x2: W - R, y2: y(lo), stroke: "#888" });
  add("line", { x1: L, y1: T, x2: L, y2: y(lo), stroke: "#888" });
  for (const v of [lo, (lo + hi) / 2, hi]) {
    add("text", { x: L - 4, y: y(v) + 4, "font-size": 10, "text-anchor": "end" }, fmt(v, hi - lo < 10 ? 2 : 0));
  }
  const step = Math.max(1, Math.ceil(labels.length / 8));
  labels.forEach((label, i) => {
    if (i % step === 0) add("text", { x: x(i), y: H - B + 14, "font-size": 10, "text-anchor": "middle" }, label);
  });
  if (options.xlabel) add("text", { x: (L + W) / 2, y: H - 6, "font-size": 10, "text-anchor": "middle" }, options.xlabel);
  if (options.reference !== undefined) {
    const ref = options.reference;
    add("line", { x1: L, y1: y(ref.value), x2: W - R, y2: y(ref.value), stroke: "#999", "stroke-dasharray": "4 3" });
    add("text", { x: W - R, y: y(ref.value) - 3, "font-size": 9, "text-anchor": "end" }, ref.label);
  }
  series.forEach((s, k) => {
    add("text", { x: W - R - 150, y: T + 12 * k + 2, "font-size": 10, fill: s.color }, s.name);
    if (options.bars) {
      const width = (W - L - R) / labels.length / (series.length + 1);
      s.values.forEach((v, i) => {
        if (v === null) return;
        const left = L + ((W - L - R) * i) / labels.length + width * (k + 0.5);
        add("rect", { x: left, y: y(v), width, height: y(lo) - y(v), fill: s.color });
      });
      return;
    }
    const points = s.values.map((v, i) => (v === null ? null : `${x(i)},${y(v)}`)).filter(Boolean);
    add("polyline", { points: points.join(" "), fill: "none", stroke: s.color, "stroke-width": 2 });
    s.values.forEach((v, i) => v !== null && add("circle", { cx: x(i), cy: y(v), r: 3, fill: s.color }));
  });
  return svg;
}

// -- pages -----------------------------------------------------------------------------------------------------
async function jobsPage() {
  const { jobs } = await json("/jobs?limit=200");
  const rows = jobs.map((job) =>
    el(
      "tr",
      { "data-job": job.id },
      el("td", {}, el("a", { href: `#/jobs/${encodeURIComponent(job.id)}` }, job.id)),
      el("td", {}, state(job.state)),
      el(
        "td",
        {},
        bar([["committed", job.pairs_done]], job.pairs_total),
        el("span", { class: "pairs" }, `${job.pairs_done} / ${job.pairs_total}`)
      ),
      cell(job.pairs_failed, true),
      cell(fmt(job.pairs_per_second), true),
      cell(seconds(job.eta_seconds), true),
      cell(job.spec.labeler),
      cell(when(job.created_at)),
      cell(when(job.finished_at))
    )
  );
  const head = ["job", "state", "pairs done / total", "failed rows", "pairs/s", "ETA", "labeler", "created", "finished"];
  return [
    el("h1", {}, "Labeling jobs"),
    jobs.length ? table(head, rows, { id: "jobs" }) : el("p", { class: "muted" }, "No jobs yet: POST /jobs or caesar label."),
  ];
}

async function storeNameOf(path) {
  const { stores } = await json("/stores");
  const found = stores.find((s) => s.path === path);
  return found ? found.name : null;
}

async function jobPage(id) {
  const job = await json(`/jobs/${encodeURIComponent(id)}`);
  const { events } = await json(`/jobs/${encodeURIComponent(id)}/events`);
  const shards = job.shards;
  const total = shards.pending + shards.running + shards.committed + shards.failed;
  const message = el("span", { id: "cancel-result", class: "muted" });
  const cancel = el(
    "button",
    {
      id: "cancel",
      class: "danger",
      onclick: async () => {
        try {
          const answer = await json(`/jobs/${encodeURIComponent(id)}/cancel`, { method: "POST" });
          message.textContent = `cancel requested: ${answer.state}`;
        } catch (error) {
          message.textContent = error.message;
          message.className = "error";
          if (error instanceof AuthError) setAuthStatus(error.message, "error");
        }
      },
    },
    "Cancel job"
  );
  if (TERMINAL.has(job.state)) cancel.setAttribute("disabled", "");
  const page = [
    el("h1", {}, "Job ", el("code", {}, job.id), " ", state(job.state)),
    el("p", {}, cancel, " ", message),
    el(
      "div",
      { class: "cards" },
      el("div", { class: "card" }, el("b", { id: "job-pairs" }, `${job.pairs_done} / ${job.pairs_total}`), "pairs done"),
      el("div", { class: "card" }, el("b", {}, job.pairs_failed), "failed rows"),
      el("div", { class: "card" }, el("b", {}, fmt(job.pairs_per_second)), "pairs/s"),
      el("div", { class: "card" }, el("b", {}, seconds(job.eta_seconds)), "ETA"),
      el("div", { class: "card" }, el("b", {}, job.attempts), "attempts"),
      job.pairs_below_confidence === null || job.pairs_below_confidence === undefined
        ? null
        : el("div", { class: "card" }, el("b", {}, job.pairs_below_confidence), `below confidence ${job.spec.min_confidence}`)
    ),
    el("h2", {}, "Shards"),
    el(
      "p",
      { id: "shards" },
      bar([["committed", shards.committed], ["running", shards.running], ["failed", shards.failed]], total),
      `${shards.committed} committed, ${shards.running} running, ${shards.pending} pending, ${shards.failed} failed`
    ),
  ];
  if (job.error) page.push(el("p", { class: "error" }, job.error));
  if (job.errors.length) page.push(el("h2", {}, "Errors"), el("ul", {}, job.errors.map((e) => el("li", {}, e))));
  if (job.state === "succeeded") {
    const name = await storeNameOf(job.spec.store);
    if (name !== null) {
      const stats = await json(`/stores/${encodePath(name)}/epochs/${job.spec.epoch}/stats`);
      page.push(
        el("h2", {}, "Failed pairs ", el("a", { href: storeHref(name, job.spec.epoch) }, "(store epoch)")),
        failedPairs(stats)
      );
    }
  }
  page.push(
    el("h2", {}, "Events"),
    table(
      ["seq", "at", "kind", "message"],
      events.map((e) => el("tr", {}, cell(e.seq, true), cell(when(e.at)), cell(e.kind), cell(e.message))),
      { id: "events" }
    ),
    el("h2", {}, "Spec"),
    el("pre", { id: "spec" }, JSON.stringify(job.spec, null, 2))
  );
  return { page, live: !TERMINAL.has(job.state) };
}

function failedPairs(stats) {
  if (!stats.failed_pairs.length) return el("p", { class: "muted", id: "failed-pairs" }, "none");
  const rows = stats.failed_pairs.map((p) =>
    el("tr", {}, cell(p.pair_id), cell(p.sequence), cell(`${p.source} -> ${p.target}`), cell(p.status), cell(p.error))
  );
  const more = stats.failed_total - stats.failed_pairs.length;
  return el(
    "div",
    { id: "failed-pairs" },
    table(["pair", "sequence", "frames", "status", "reason"], rows),
    more > 0 ? el("p", { class: "muted" }, `... ${more} more`) : null
  );
}

const encodePath = (name) => name.split("/").map(encodeURIComponent).join("/");
const storeHref = (name, epoch) => `#/store/${epoch}/${encodeURIComponent(name)}`;

async function storesPage() {
  const { stores } = await json("/stores");
  const rows = stores.map((s) =>
    el(
      "tr",
      { "data-store": s.name },
      el("td", { class: "store-name" }, s.name),
      cell(s.path),
      el("td", {}, s.epochs.map((e) => [el("a", { href: storeHref(s.name, e) }, `epoch ${e}`), " "]))
    )
  );
  return [
    el("h1", {}, "Label stores"),
    stores.length ? table(["store", "path", "committed epochs"], rows, { id: "stores" }) : el("p", { class: "muted" }, "No stores with committed epochs yet."),
  ];
}

async function storePage(epoch, name) {
  const stats = await json(`/stores/${encodePath(name)}/epochs/${epoch}/stats`);
  const levels = stats.quantile_levels.map((q) => `q${Math.round(q * 100)}`);
  const quantileRows = Object.entries(stats.quantiles).map(([column, values]) =>
    el("tr", { "data-column": column }, cell(column), (values || levels.map(() => null)).map((v) => cell(fmt(v, 3), true)))
  );
  const statusRows = Object.entries(stats.by_status).map(([status, n]) =>
    el("tr", { "data-status": status }, cell(status), cell(n, true))
  );
  const binRows = stats.by_distance.map((b) =>
    el(
      "tr",
      { "data-bin": b.bin },
      cell(b.bin),
      cell(b.total, true),
      cell(b.by_status.ok || 0, true),
      cell(b.total - (b.by_status.ok || 0), true),
      cell(fmt(b.gt_inlier_ratio_median, 3), true),
      cell(fmt(b.confidence_median, 3), true),
      cell(b.low_confidence, true)
    )
  );
  const labels = stats.quantiles.n_labels;
  const bins = stats.by_distance.map((b) => b.bin.replace("out_of_range", "other"));
  return [
    el("h1", {}, "Store ", el("code", { id: "store-name" }, stats.store), `, epoch ${stats.epoch}`),
    el(
      "div",
      { class: "cards" },
      el("div", { class: "card" }, el("b", { id: "stat-pairs" }, stats.pairs), "pairs"),
      el("div", { class: "card" }, el("b", { id: "stat-failed" }, stats.failed_total), "failed pairs"),
      el("div", { class: "card" }, el("b", { id: "stat-labels" }, labels ? fmt(labels[2], 0) : "-"), "labels per pair (median)"),
      el("div", { class: "card" }, el("b", { id: "stat-bytes" }, `${(stats.bytes / 1e6).toFixed(2)} MB`), "on disk"),
      el("div", { class: "card" }, el("b", { id: "stat-teachers" }, stats.teacher_versions.join(", ")), "teacher version")
    ),
    el("h2", {}, "Pairs by status"),
    table(["status", "pairs"], statusRows, { id: "by-status" }),
    el("h2", {}, "Pairs by distance bin (m)"),
    plot(
      "pairs per distance bin",
      bins,
      [
        { name: "ok", values: stats.by_distance.map((b) => b.by_status.ok || 0), color: "#3c9a4f" },
        { name: "failed", values: stats.by_distance.map((b) => b.total - (b.by_status.ok || 0)), color: "#d9534f" },
      ],
      { bars: true, min: 0, xlabel: "distance bin (m)" }
    ),
    table(["bin", "pairs", "ok", "failed", "median tIR", "median confidence", "confidence < 0.5"], binRows, { id: "by-distance" }),
    el("h2", {}, "Quantiles over labeled pairs"),
    table(["column", ...levels], quantileRows, { id: "quantiles" }),
    el("h2", {}, "Failed pairs"),
    failedPairs(stats),
  ];
}

async function runsPage() {
  const { runs } = await json("/runs");
  const rows = runs.map((r) =>
    el(
      "tr",
      { "data-run": r.name },
      el("td", {}, el("a", { href: `#/runs/${encodeURIComponent(r.name)}` }, r.name)),
      cell(r.epochs, true),
      cell(new Date(r.updated_at * 1000).toLocaleString()),
      cell(r.path)
    )
  );
  return [
    el("h1", {}, "Training runs"),
    runs.length ? table(["run", "epochs done", "updated", "folder"], rows, { id: "runs" }) : el("p", { class: "muted" }, "No caesar train folders under the store roots."),
  ];
}

async function runPage(name) {
  const run = await json(`/runs/${encodePath(name)}/epochs`);
  const records = run.records;
  const epochs = records.map((r) => String(r.epoch));
  const rows = records.map((r) =>
    el(
      "tr",
      { "data-epoch": r.epoch },
      cell(r.epoch, true),
      cell(r.i_max, true),
      cell(r.teacher_version),
      cell(r.teacher_update),
      cell(`${r.pairs_ok} / ${r.pairs}`, true),
      cell(pct(r.tir), true),
      cell(`${fmt(r.ar_before)} -> ${fmt(r.ar_after)}`, true),
      cell(fmt(r.loss_reg, 3), true),
      cell(r.spd ? fmt(r.loss_spd, 3) : "n/a", true),
      cell(`${fmt(r.val_rho1, 3)} / ${fmt(r.val_rho5, 3)}`, true),
      cell(seconds(r.label_seconds), true),
      cell(seconds(r.train_seconds), true)
    )
  );
  const head = ["epoch", "I_max", "teacher", "update", "pairs ok", "tIR", "AR before -> after", "L_reg", "L_SPD", "val rho1 / rho5", "labeling", "training"];
  const page = [
    el("h1", {}, "Training run ", el("code", {}, run.name)),
    table(head, rows, { id: "epochs" }),
    plot("label inlier ratio tIR (%)", epochs, [{ name: "tIR", values: records.map((r) => (r.tir === null ? null : 100 * r.tir)), color: "#4a8fe0" }], { min: 0, xlabel: "epoch" }),
    plot(
      "average rank (1 = nearest neighbour)",
      epochs,
      [
        { name: "before SATR", values: records.map((r) => r.ar_before), color: "#d9822b" },
        { name: "after SATR", values: records.map((r) => r.ar_after), color: "#3c9a4f" },
      ],
      // the ranks run from 1 to K (DCRM's candidates, 5 by default): scaled to the data, noise looks like a trend
      { min: 1, max: 5, reference: { value: 3, label: "chance, (K + 1) / 2 for the default K = 5" }, xlabel: "epoch" }
    ),
  ];
  if (run.plots.length) {
    page.push(el("h2", {}, "The loop's plots"));
    for (const file of run.plots) {
      const blob = await (await api(`/runs/${encodePath(name)}/plots/${file}`)).blob();
      page.push(el("img", { class: "plot", alt: file, src: URL.createObjectURL(blob) }));
    }
  }
  return page;
}

// -- routing ---------------------------------------------------------------------------------------------------
function route() {
  const parts = location.hash.replace(/^#\/?/, "").split("/");
  const [kind, ...rest] = parts;
  if (kind === "jobs" && rest.length) return { name: "job", run: () => jobPage(decodeURIComponent(rest.join("/"))) };
  if (kind === "stores") return { name: "stores", run: storesPage };
  if (kind === "store") return { name: "store", run: () => storePage(rest[0], decodeURIComponent(rest.slice(1).join("/"))) };
  if (kind === "runs" && rest.length) return { name: "run", run: () => runPage(decodeURIComponent(rest.join("/"))) };
  if (kind === "runs") return { name: "runs", run: runsPage };
  return { name: "jobs", run: jobsPage };
}

async function render() {
  clearTimeout(timer);
  const mine = ++generation;
  const current = route();
  document.querySelectorAll("nav a[id]").forEach((a) => a.classList.toggle("active", current.name.startsWith(a.id.slice(4, -1))));
  let live = POLL_MS[current.name] > 0;
  let content;
  try {
    const result = await current.run();
    if (result && !Array.isArray(result) && result.page) {
      content = result.page;
      live = live && result.live;
    } else content = result;
  } catch (error) {
    live = false;
    content = [el("p", { class: "error", id: "page-error" }, error.message)];
    if (error instanceof AuthError) setAuthStatus(error.message, "error");
  }
  if (mine !== generation) return;
  document.getElementById("page").replaceChildren(...[content].flat());
  document.body.dataset.page = current.name;
  if (live) timer = setTimeout(render, POLL_MS[current.name]);
}

document.getElementById("token-form").addEventListener("submit", (event) => {
  event.preventDefault();
  sessionStorage.setItem(TOKEN_KEY, document.getElementById("token").value.trim());
  document.getElementById("token").value = "";
  render();
});
document.getElementById("token-forget").addEventListener("click", () => {
  sessionStorage.removeItem(TOKEN_KEY);
  setAuthStatus("token forgotten", "");
  render();
});
window.addEventListener("hashchange", render);
render();
