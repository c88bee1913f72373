// tagdock dashboard: the vehicle's live map (tagdock agent --live-map) beside the
// topside's versions, and adopting it as a new version (stored with source "live",
// sent back to the vehicle like an upload). Uses app.js's helpers ($, api, fmt,
// state, refreshVersions, refreshStatus); polls /api/live_map/info every 2 s.
"use strict";

const liveMap = { info: null };

function liveMapCard() {
  const card = document.createElement("div");
  card.className = "card";
  card.dataset.testid = "live-map";
  card.innerHTML = `
    <h2>Live map <span class="dim">(made on board)</span></h2>
    <dl class="grid">
      <dt>mapper</dt><dd id="live-state" data-testid="live-state">–</dd>
      <dt>tags</dt><dd id="live-tags" data-testid="live-tags">–</dd>
      <dt>keyframes</dt><dd id="live-keyframes">–</dd>
      <dt>received</dt><dd id="live-age">–</dd>
      <dt>grew from</dt><dd id="live-start" data-testid="live-start">–</dd>
      <dt>vs current</dt><dd id="live-diff" data-testid="live-diff">–</dd>
    </dl>
    <div class="row">
      <button id="live-adopt" data-testid="adopt-live-map" disabled>Adopt as new version</button>
      <a id="live-download" class="button" href="/api/live_map?download=true">Download</a>
    </div>
    <div id="live-result" data-testid="live-result" class="small"></div>`;
  const maps = $("versions").closest(".card");
  maps.parentNode.insertBefore(card, maps.nextSibling);
  $("live-adopt").addEventListener("click", adoptLiveMap);
}

function renderLiveMap() {
  const info = liveMap.info;
  const v = state.status && (state.status.vehicles || {})[state.vehicle];
  const lm = v && v.status ? v.status.live_map : null;
  $("live-state").textContent = lm
    ? `${lm.state}${lm.keyframes_skipped ? `, ${lm.keyframes_skipped} keyframes skipped` : ""}${lm.error ? ` – ${lm.error}` : ""}`
    : "off";
  $("live-state").className = lm && (lm.state === "failed" || lm.state === "behind") ? "error" : "";
  $("live-adopt").disabled = !info;
  if (!info) {
    $("live-tags").textContent = "none received";
    return;
  }
  $("live-tags").textContent = `${info.tags}${info.gravity_aligned ? " (gravity-aligned)" : ""}`;
  $("live-keyframes").textContent = info.keyframes === null ? "–" : info.keyframes;
  $("live-age").textContent = `${fmt(info.age_s, 1)} s ago`;
  $("live-start").textContent = info.start_version
    ? `v${info.start_version}`
    : `nothing (its own frame${info.anchor === null ? "" : `, anchored on tag ${info.anchor}`})`;
  if (info.current_version === null) {
    $("live-diff").textContent = "no version yet";
  } else {
    const parts = [];
    if (info.added.length) parts.push(`new ${info.added.join(", ")}`);
    if (info.missing.length) parts.push(`not seen ${info.missing.join(", ")}`);
    if (info.moved_max_m !== null) parts.push(`moved up to ${fmt(1000 * info.moved_max_m, 1)} mm`);
    $("live-diff").textContent = `v${info.current_version}: ${parts.join("; ") || "same tags"}`;
  }
}

async function refreshLiveMap() {
  try {
    liveMap.info = await api("GET", "/api/live_map/info");
  } catch (_e) {
    liveMap.info = null;
  }
  renderLiveMap();
}

async function adoptLiveMap() {
  const out = $("live-result");
  $("live-adopt").disabled = true;
  try {
    const { version } = await api("POST", "/api/live_map/adopt");
    out.className = "small success";
    out.textContent = `Stored as version ${version} and sent to the vehicle.`;
    refreshVersions();
    refreshStatus();
  } catch (e) {
    out.className = "small error";
    out.textContent = `Not adopted: ${e.message}`;
  }
  refreshLiveMap();
}

function startLiveMap() {
  liveMapCard();
  refreshLiveMap();
  setInterval(refreshLiveMap, 2000);
}

startLiveMap();
