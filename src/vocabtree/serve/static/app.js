// The vocabtree page: query by image, ranked results, a query/result pair with its inliers drawn,
// and (with the API key) uploads. Plain JavaScript over the JSON API; nothing from the network.
"use strict";

const $ = (id) => document.getElementById(id);
const state = { queryUrl: null, query: null, writable: false };
const KEY_STORE = "vocabtree-api-key";

function say(el, text, isError = false) {
  el.textContent = text;
  el.classList.toggle("error", isError);
}

async function answer(response) {
  let body = null;
  try { body = await response.json(); } catch (e) { body = null; }
  if (!response.ok) throw new Error((body && body.error) || `${response.status} ${response.statusText}`);
  return body;
}

async function loadInfo() {
  try {
    const info = await answer(await fetch("/api/info"));
    state.writable = info.writable;
    const v = info.vocabulary || {};
    $("figures").textContent = `${info.images} images · ${info.words} words · ${v.feature || ""} ` +
      `· score ${info.score} · ${info.writable ? "accepts uploads with the API key" : "read-only"}`;
    showUpload();
  } catch (e) {
    say($("figures"), `cannot read the database: ${e.message}`, true);
  }
}

async function query(file) {
  if (!file) return;
  if (state.queryUrl) URL.revokeObjectURL(state.queryUrl);
  state.queryUrl = URL.createObjectURL(file);
  const preview = $("query-preview");
  preview.src = state.queryUrl;
  preview.hidden = false;
  const form = new FormData();
  form.append("image", file, file.name || "pasted image");
  const top = Math.max(1, Math.min(100, parseInt($("top").value, 10) || 12));
  const verify = $("verify").checked;
  say($("status"), `searching for ${file.name || "the pasted image"}…`);
  $("results").replaceChildren();
  $("timing").textContent = "";
  try {
    const res = await answer(await fetch(`/api/query?top=${top}&verify=${verify}`, { method: "POST", body: form }));
    render(res, verify);
  } catch (e) {
    say($("status"), e.message, true);
  }
}

function render(res, verify) {
  state.query = { width: res.width, height: res.height };
  const n = res.results.length;
  const verified = res.results.filter((r) => r.verified).length;
  say($("status"), n ? `${n} results` + (verify ? `, ${verified} verified` : "") : "no match in the database");
  const t = res.timing_ms;
  $("timing").textContent = Object.entries(t).map(([k, v]) => `${k} ${v} ms`).join(" · ");
  res.results.forEach((r, i) => {
    const card = document.createElement("div");
    card.className = "result";
    card.dataset.resultId = r.id;
    card.dataset.score = r.score;
    if (r.verified) card.dataset.verified = "true";
    const img = document.createElement("img");
    img.src = r.thumbnail;
    img.alt = r.path;
    img.loading = "lazy";
    const meta = document.createElement("div");
    meta.className = "meta";
    const line = document.createElement("div");
    line.textContent = `#${i + 1}  ${r.score.toFixed(4)}`;
    if (verify) {
      const badge = document.createElement("span");
      badge.className = "badge " + (r.verified ? "verified" : "rejected");
      badge.textContent = r.verified ? `verified · ${r.inliers} inliers` : `${r.inliers} inliers`;
      line.append(badge);
    }
    if (r.reranked) {
      const why = document.createElement("span");
      why.className = "badge reranked";
      why.textContent = `↑ ${r.reranked}`;
      why.title = r.reranked === "inliers"
        ? "ranked above results that score more: verified results come first, by inliers"
        : "ranked above results that score more: by its score and spatial consensus";
      line.append(why);
    }
    const path = document.createElement("div");
    path.className = "path";
    path.textContent = r.path.split(/[\\/]/).pop();  // the file name; the whole path on hover
    path.title = r.path;
    meta.append(line, path);
    card.append(img, meta);
    card.addEventListener("click", () => openPair(r));
    $("results").append(card);
  });
}

function loaded(src) {
  return new Promise((resolve, reject) => {
    const img = new Image();
    img.onload = () => resolve(img);
    img.onerror = () => reject(new Error(`cannot load ${src}`));
    img.src = src;
  });
}

async function openPair(r) {
  const dialog = $("pair");
  $("pair-title").textContent = `query ↔ ${r.path} (id ${r.id}, score ${r.score.toFixed(4)})`;
  $("pair-caption").textContent = "loading…";
  dialog.showModal();
  try {
    const [q, d] = await Promise.all([loaded(state.queryUrl), loaded(r.view)]);
    drawPair(q, d, r);
  } catch (e) {
    $("pair-caption").textContent = e.message;
  }
}

function drawPair(q, d, r) {
  const height = Math.min(480, Math.max(q.naturalHeight, d.naturalHeight));
  const sq = height / q.naturalHeight, sd = height / d.naturalHeight;
  const gap = 12, wq = q.naturalWidth * sq, wd = d.naturalWidth * sd;
  const canvas = $("pair-canvas");
  canvas.width = Math.round(wq + gap + wd);
  canvas.height = height;
  const g = canvas.getContext("2d");
  g.fillStyle = "#fff";
  g.fillRect(0, 0, canvas.width, canvas.height);
  g.drawImage(q, 0, 0, wq, height);
  g.drawImage(d, wq + gap, 0, wd, height);
  // coordinates are in each image's original pixels (as decoded by the server)
  const kq = [wq / state.query.width, height / state.query.height];
  const kd = [wd / r.width, height / r.height];
  const matches = r.matches || [];
  g.lineWidth = 1;
  g.strokeStyle = r.verified ? "rgba(19,124,58,0.75)" : "rgba(154,103,0,0.75)";
  for (const [xq, yq, xd, yd] of matches) {
    g.beginPath();
    g.moveTo((xq + 0.5) * kq[0], (yq + 0.5) * kq[1]);
    g.lineTo(wq + gap + (xd + 0.5) * kd[0], (yd + 0.5) * kd[1]);
    g.stroke();
  }
  if (r.polygon) {
    g.strokeStyle = "#2857c5";
    g.lineWidth = 3;
    g.beginPath();
    r.polygon.forEach(([x, y], i) => {
      const px = wq + gap + (x + 0.5) * kd[0], py = (y + 0.5) * kd[1];
      if (i === 0) g.moveTo(px, py); else g.lineTo(px, py);
    });
    g.closePath();
    g.stroke();
  }
  const model = r.model ? r.model.type : "no model";
  $("pair-caption").textContent = r.inliers === undefined ? "not verified (tick “verify geometrically”)" :
    `${r.verified ? "verified" : "not verified"}: ${r.inliers} inliers, ${model}` +
    (r.polygon ? "; blue: the query's outline in the result" : "");
}

function showUpload() {
  // the form shows with a key on a writable server; an upload's outcome stays until the key changes
  const key = $("key").value.trim();
  $("upload-fields").hidden = !(key && state.writable);
  if (!state.writable) say($("upload-status"), "this server is read-only (started without an API key)");
  else if (!key) say($("upload-status"), "enter the API key to add images");
}

async function upload(event) {
  event.preventDefault();
  const files = $("uploads").files;
  if (!files.length) { say($("upload-status"), "choose images first", true); return; }
  const form = new FormData();
  for (const f of files) form.append("images", f, f.name);
  say($("upload-status"), `adding ${files.length} image(s)…`);
  try {
    const res = await answer(await fetch("/api/images", {
      method: "POST", body: form, headers: { Authorization: `Bearer ${$("key").value.trim()}` } }));
    const skipped = res.skipped.map((s) => s.error).join("; ");
    say($("upload-status"), `added ${res.ids.length}, already there ${res.duplicates.length}` +
      (res.skipped.length ? `, skipped ${res.skipped.length}: ${skipped}` : ""), res.skipped.length > 0);
    loadInfo();
  } catch (e) {
    say($("upload-status"), e.message, true);
  }
}

function setUp() {
  const input = $("image"), drop = $("drop");
  input.addEventListener("change", () => query(input.files[0]));
  ["dragenter", "dragover"].forEach((t) => drop.addEventListener(t, (e) => {
    e.preventDefault(); drop.classList.add("over"); }));
  ["dragleave", "drop"].forEach((t) => drop.addEventListener(t, () => drop.classList.remove("over")));
  drop.addEventListener("drop", (e) => { e.preventDefault(); query(e.dataTransfer.files[0]); });
  window.addEventListener("paste", (e) => {
    const file = [...(e.clipboardData ? e.clipboardData.files : [])].find((f) => f.type.startsWith("image/"));
    if (file) query(file);
  });
  $("key").value = localStorage.getItem(KEY_STORE) || "";
  $("key").addEventListener("input", () => {
    localStorage.setItem(KEY_STORE, $("key").value.trim());
    say($("upload-status"), "");
    showUpload();
  });
  $("upload").addEventListener("submit", upload);
  loadInfo();
}

setUp();
