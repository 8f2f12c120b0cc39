// Control room: live alarms over server-sent events, per-train wheel diagram, per-wheel detail.
"use strict";
const TIERS = ["none", "watch", "maintenance", "urgent"];
const state = {key: localStorage.getItem("trackside.key") || "", lastEventId: null, alarms: new Map(),
               trains: new Map(), selected: null, ackTarget: null};

function authHeaders() { return state.key ? {"Authorization": "Bearer " + state.key} : {}; }

async function api(path, opts) {
  const r = await fetch(path, {...(opts || {}), headers: {...authHeaders(), ...((opts || {}).headers || {})}});
  if (!r.ok) {
    let detail = r.statusText;
    try { detail = (await r.json()).detail; } catch (e) { /* not JSON */ }
    throw new Error(`${r.status}: ${typeof detail === "string" ? detail : JSON.stringify(detail)}`);
  }
  return r.json();
}

const enc = id => id.split("/").map(encodeURIComponent).join("/");
const utc = t => new Date(t * 1000).toISOString().replace("T", " ").slice(0, 19);

// -- alarms -------------------------------------------------------------------------------
function alarmRow(a, fresh) {
  const tbody = document.querySelector("#alarms tbody");
  let tr = tbody.querySelector(`tr[data-alarm-id="${CSS.escape(a.alarm_id)}"]`);
  if (!tr) {
    tr = document.createElement("tr");
    tr.dataset.alarmId = a.alarm_id;
    const rows = [...tbody.rows];
    const after = rows.find(r => state.alarms.get(r.dataset.alarmId).t_s < a.t_s);
    tbody.insertBefore(tr, after || null);
    if (fresh) tr.classList.add("new");
  }
  state.alarms.set(a.alarm_id, a);
  tr.className = (fresh ? "new " : "") + a.state;
  tr.innerHTML = "";
  const cells = [utc(a.t_s), a.site, a.vehicle || "–", a.axle_index, a.side, a.tier,
                 a.reason + (a.escalation ? ` (${a.escalation})` : ""),
                 a.state === "acknowledged" ? `ack: ${a.acked_by}${a.ack_comment ? " – " + a.ack_comment : ""}` : "open"];
  cells.forEach((text, i) => {
    const td = tr.insertCell();
    td.textContent = text;
    if (i === 5) td.className = "tier tier-" + a.tier;
  });
  const td = tr.insertCell();
  if (a.state === "open") {
    const b = document.createElement("button");
    b.textContent = "Acknowledge";
    b.className = "ack";
    b.onclick = ev => { ev.stopPropagation(); openAck(a.alarm_id); };
    td.appendChild(b);
  }
  tr.onclick = () => selectTrain(a.passage_id, a.axle_index, a.side);
  document.getElementById("alarm-count").textContent = `(${state.alarms.size})`;
}

function openAck(alarmId) {
  state.ackTarget = alarmId;
  document.getElementById("ack-target").textContent = alarmId;
  document.getElementById("ack-error").textContent = "";
  document.getElementById("ack-dialog").showModal();
}

async function submitAck(ev) {
  ev.preventDefault();
  if (ev.submitter && ev.submitter.value === "cancel") { document.getElementById("ack-dialog").close(); return; }
  try {
    const a = await api(`/api/v1/alarms/${enc(state.ackTarget)}/ack`, {
      method: "POST", headers: {"Content-Type": "application/json"},
      body: JSON.stringify({operator: document.getElementById("ack-operator").value,
                            comment: document.getElementById("ack-comment").value})});
    alarmRow(a, false);
    document.getElementById("ack-dialog").close();
  } catch (e) {
    document.getElementById("ack-error").textContent = e.message;
  }
}

// -- live events (fetch-based so the API key header can be sent; resumes with Last-Event-ID) --
function setLink(up) {
  const el = document.getElementById("link");
  el.className = "link " + (up ? "up" : "down");
  el.textContent = up ? "live" : "reconnecting";
}

function onEvent(kind, data) {
  if (kind === "alarm" || kind === "escalation" || kind === "ack") alarmRow(data, kind !== "ack");
  else if (kind === "passage") addTrain(data, true);
}

async function streamEvents() {
  for (;;) {
    try {
      const headers = {...authHeaders(), "Accept": "text/event-stream"};
      if (state.lastEventId) headers["Last-Event-ID"] = state.lastEventId;
      const r = await fetch("/api/v1/events", {headers});
      if (!r.ok) throw new Error(`events: ${r.status}`);
      setLink(true);
      const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
      let buf = "";
      for (;;) {
        const {value, done} = await reader.read();
        if (done) break;
        buf += value.replace(/\r\n?/g, "\n");
        let cut;
        while ((cut = buf.indexOf("\n\n")) >= 0) {
          const block = buf.slice(0, cut); buf = buf.slice(cut + 2);
          let kind = "message", data = [], id = null;
          for (const line of block.split("\n")) {
            if (!line || line.startsWith(":")) continue;
            const i = line.indexOf(":");
            const field = i < 0 ? line : line.slice(0, i), val = i < 0 ? "" : line.slice(i + 1).replace(/^ /, "");
            if (field === "event") kind = val; else if (field === "data") data.push(val); else if (field === "id") id = val;
          }
          if (id !== null) state.lastEventId = id;
          if (data.length && kind !== "overflow") onEvent(kind, JSON.parse(data.join("\n")));
        }
      }
    } catch (e) {
      console.warn("event stream:", e.message);
    }
    setLink(false);
    await new Promise(res => setTimeout(res, 2000));
  }
}

// -- trains and wheels --------------------------------------------------------------------
function addTrain(p, fresh) {
  if (state.trains.has(p.passage_id)) return;
  state.trains.set(p.passage_id, p);
  const sel = document.getElementById("trains");
  const opt = new Option(`${utc(p.t_start_s)} ${p.site} ${p.train_id || ""} (${p.axle_count} axles)`, p.passage_id);
  if (fresh) sel.insertBefore(opt, sel.firstChild); else sel.appendChild(opt);
  if (!state.selected) selectTrain(p.passage_id);
}

async function selectTrain(passageId, axle, side) {
  state.selected = passageId;
  document.getElementById("trains").value = passageId;
  const svg = document.getElementById("wheels");
  let report;
  try { report = await api(`/api/v1/trains/${enc(passageId)}/report`); }
  catch (e) { document.getElementById("train-summary").textContent = e.message; return; }
  document.getElementById("train-summary").textContent =
    `${report.passage_id} · train ${report.train_id || "unknown"} · ${report.direction} · ${report.axle_count} axles` +
    (report.complete ? "" : ` · waiting for ${report.missing_wheels.length} verdict(s)`) +
    (report.degraded.length ? ` · data degraded: ${report.degraded.join("; ")}` : "");
  while (svg.firstChild) svg.removeChild(svg.firstChild);
  const byWheel = new Map(report.wheels.map(w => [`${w.axle_index}/${w.side}`, w]));
  const pitch = 34, n = report.axle_count;
  svg.setAttribute("viewBox", `0 0 ${Math.max(60 + pitch * n, 200)} 120`);
  svgEl("text", {x: 2, y: 34}, svg).textContent = "left";
  svgEl("text", {x: 2, y: 94}, svg).textContent = "right";
  for (let i = 1; i <= n; i++) {
    const x = 40 + pitch * i;
    svgEl("line", {x1: x, x2: x, y1: 30, y2: 90, stroke: "#777", "stroke-width": 3}, svg);
    svgEl("text", {x, y: 62, "text-anchor": "middle"}, svg).textContent = i;
    for (const [s, y] of [["left", 30], ["right", 90]]) {
      const w = byWheel.get(`${i}/${s}`);
      const c = svgEl("circle", {cx: x, cy: y, r: 11, class: `wheel tier-${w ? w.alarm : "unknown"}`,
                                 "data-wheel": `${i}/${s}`}, svg);
      svgEl("title", {}, c).textContent = w ? `axle ${i} ${s}: ${w.alarm}` + (w.vehicle ? ` · ${w.vehicle} axle ${w.axle_in_vehicle}` : "") : "no verdict yet";
      if (w) c.onclick = () => showWheel(passageId, i, s);
    }
  }
  if (axle) showWheel(passageId, axle, side);
}

async function showWheel(passageId, axle, side) {
  document.querySelectorAll("#wheels .wheel").forEach(c => c.classList.toggle("selected", c.dataset.wheel === `${axle}/${side}`));
  document.getElementById("wheel-title").textContent = `${passageId} · axle ${axle} ${side}`;
  const link = document.getElementById("recording-link");
  link.hidden = true;
  const strainDiv = document.getElementById("strain-plots");
  strainDiv.innerHTML = "";
  let detail;
  try { detail = await api(`/api/v1/trains/${enc(passageId)}/wheels/${axle}/${side}/evidence`); }
  catch (e) { document.getElementById("wheel-verdict").textContent = e.message; linePlot(document.getElementById("spectrum"), [], {}); return; }
  const v = detail.verdict;
  document.getElementById("wheel-verdict").textContent =
    `tier ${v.alarm} · ${v.speed_kmh.toFixed(1)} km/h · static load ${v.static_load_kN === null ? "–" : v.static_load_kN.toFixed(1) + " kN"}\n` +
    `flat: ${v.flat.status}, ${v.flat.detected ? v.flat.defects.map(d => (d.depth_mm === null ? "?" : d.depth_mm.toFixed(2)) + " mm" + (d.kind ? ` ${d.kind}` : "")).join(", ") : "none"}\n` +
    `polygon: ${v.polygon.status}, ${v.polygon.detected ? `order ${v.polygon.order} at ${v.polygon.level_db === null ? "?" : v.polygon.level_db.toFixed(1)} dB` : "none"}`;
  link.href = `/api/v1/recordings/${enc(passageId)}/file`;
  link.hidden = false;
  for (const hit of detail.strain_around_hits) {
    const svg = svgEl("svg", {class: "plot", width: 560, height: 200}, strainDiv);
    const series = hit.gratings.map((g, j) => ({label: g, x: hit.t_rel_ms, y: hit.strain_ue.map(row => row[j])}));
    linePlot(svg, series, {xlabel: `ms from hit at ${utc(hit.t_s)}`, ylabel: "microstrain"});
  }
  if (!detail.strain_around_hits.length) strainDiv.textContent = "no hits on this wheel";
  const spectrum = detail.evidence && detail.evidence.polygon_spectrum;
  const series = [];
  if (spectrum) {
    for (const [layout, channels] of Object.entries(spectrum.layouts)) {
      for (const [name, ch] of Object.entries(channels)) {
        const log = a => a.map(p => (p === null || p <= 0) ? null : Math.log10(p));
        series.push({label: `${layout}/${name}`, x: spectrum.orders, y: log(ch.pi)});
        series.push({label: "", x: spectrum.orders, y: log(ch.reference_pi), dashed: true,
                     colour: PALETTE[(series.length - 1) / 2 % PALETTE.length]});
      }
    }
  }
  linePlot(document.getElementById("spectrum"), series, {xlabel: "polygon order", ylabel: "log10 PI (dashed: round-wheel reference)"});
}

// -- start ----------------------------------------------------------------------------------
async function start() {
  const keyInput = document.getElementById("key");
  keyInput.value = state.key;
  keyInput.onchange = () => { state.key = keyInput.value; localStorage.setItem("trackside.key", state.key); };
  document.getElementById("ack-form").addEventListener("submit", submitAck);
  document.getElementById("trains").onchange = ev => selectTrain(ev.target.value);
  try {
    const alarms = await api("/api/v1/alarms?limit=200");
    alarms.reverse().forEach(a => alarmRow(a, false));
    (await api("/api/v1/trains?limit=50")).forEach(p => addTrain(p, false));
  } catch (e) {
    document.getElementById("train-summary").textContent = e.message;
  }
  streamEvents();
}
start();
