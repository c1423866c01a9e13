(function(){
  const every = {{ refresh_ms|int }};
  const url = "api/status";
  function txt(id, v){ const e = document.getElementById(id); if (e) e.textContent = v; }
  async function tick(){
    try {
      const r = await fetch(url, {credentials: "same-origin", cache: "no-store"});
      if (r.ok) {
        const s = await r.json();
        txt("state", s.state);
        const p = s.progress;
        const bar = document.getElementById("progress");
        if (p && s.current) {
          bar.value = p.fraction; bar.hidden = false;
          txt("phase", p.phase); txt("percent", Math.round(100 * p.fraction) + " %");
          txt("detail", p.detail); txt("current", s.current.plant_id + " (" + s.current.source + ")");
        } else {
          bar.hidden = true; txt("phase", "-"); txt("percent", ""); txt("detail", ""); txt("current", "none");
        }
        txt("disk", s.disk.free_gb === null ? "cannot read the free space" : s.disk.free_gb.toFixed(1) + " GB free");
        txt("fit", s.disk.captures_fit === null ? "?" : String(s.disk.captures_fit));
        txt("updated", s.updated_utc || "");
        for (const [name, l] of Object.entries(s.lamps || {})) {
          const e = document.getElementById("lamp-" + name);
          if (e) { e.textContent = l.state; e.className = "lamp-" + l.state; }
        }
      }
    } catch (e) { txt("updated", "no answer from the station"); }
    setTimeout(tick, every);
  }
  setTimeout(tick, every);
})();
