// The fused parking map: stalls drawn from /view.json, followed live by polling its change
// cursor. The colours and fades come from the service (palette); the belief is predicted
// to the service's time with the same Markov decay as agent.model.belief.
"use strict";
(() => {
  const POLL_MS = 1000; // the page follows the map this often (the service's cursor)
  const SVGNS = "http://www.w3.org/2000/svg";
  const svg = document.getElementById("map");
  const info = document.getElementById("info");
  const state = {
    cursor: null,
    t: null,
    clock: "now",
    palette: null,
    stalls: new Map(),
    bounds: null,
    view: null,
    selected: null,
    hovered: null,
  };
  // For people and tests: the poll interval, the number of updates applied, the cursor.
  window.parkmap = { pollMs: POLL_MS, updates: 0, cursor: null, state };
  document.documentElement.dataset.pollMs = String(POLL_MS);

  // The class of a value: how many edges lie at or below it (numpy searchsorted "right").
  function classOf(edges, v) {
    let k = 0;
    while (k < edges.length && edges[k] <= v) k++;
    return k;
  }

  // P(occupied) at t: the belief after its last observation relaxing toward the prior.
  function pAt(s, t) {
    const dt = s.t0 === null ? 0 : Math.max(t - s.t0, 0);
    return s.prior + (s.p0 - s.prior) * Math.exp(-s.rate * dt);
  }

  function paint(s) {
    const pal = state.palette;
    const p = pAt(s, state.t);
    const fill = pal.colours[classOf(pal.p_edges, p)];
    const op =
      s.t0 === null
        ? pal.unseen_opacity
        : pal.age_opacity[classOf(pal.age_edges_s, Math.max(state.t - s.t0, 0))];
    const pText = p.toFixed(3);
    if (s.fill !== fill) s.el.setAttribute("fill", (s.fill = fill));
    if (s.op !== op) s.el.setAttribute("fill-opacity", String((s.op = op)));
    if (s.pText !== pText) s.el.dataset.p = s.pText = pText;
    s.el.classList.toggle("unseen", s.t0 === null);
  }

  // -- drawing ---------------------------------------------------------------------------

  function pathOf(ring) {
    return "M" + ring.map(([x, y]) => x + "," + -y).join("L") + "Z";
  }

  function el(name, attrs) {
    const e = document.createElementNS(SVGNS, name);
    for (const k in attrs) e.setAttribute(k, attrs[k]);
    return e;
  }

  function build(doc) {
    state.palette = doc.palette;
    state.stalls.clear();
    svg.replaceChildren();
    const lines = el("g", { class: "lines" });
    const stalls = el("g", { class: "stalls" });
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    const grow = ([x, y]) => {
      x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, -y); y1 = Math.max(y1, -y);
    };
    for (const ln of doc.lines) {
      ln.xy.forEach(grow);
      lines.appendChild(
        el("polyline", { class: ln.kind, points: ln.xy.map(([x, y]) => x + "," + -y).join(" ") })
      );
    }
    for (const s of doc.stalls) {
      s.ring.forEach(grow);
      s.el = el("path", { class: "stall", d: pathOf(s.ring), "data-id": s.id });
      delete s.ring;
      stalls.appendChild(s.el);
      state.stalls.set(s.id, s);
    }
    svg.append(lines, stalls);
    if (!isFinite(x0)) { x0 = y0 = -50; x1 = y1 = 50; }
    const pad = Math.max(x1 - x0, y1 - y0) * 0.04 + 2;
    const b = { x: x0 - pad, y: y0 - pad, w: x1 - x0 + 2 * pad, h: y1 - y0 + 2 * pad };
    const same = state.bounds && ["x", "y", "w", "h"].every((k) => state.bounds[k] === b[k]);
    state.bounds = b;
    if (!same || !state.view) setView({ ...b });
    else setView(state.view);
    buildLegend();
    if (state.selected && !state.stalls.has(state.selected)) state.selected = null;
  }

  function apply(doc) {
    if (doc.full) build(doc);
    else {
      for (const u of doc.stalls) {
        const s = state.stalls.get(u.id);
        if (s) Object.assign(s, u);
      }
    }
    state.t = doc.t;
    state.clock = doc.clock;
    for (const s of state.stalls.values()) paint(s);
    showCounts(doc.counts, doc.not_in_map);
    const when = new Date(doc.t * 1000);
    const asof = document.getElementById("asof");
    asof.textContent = when.toLocaleTimeString() + (doc.clock === "latest" ? " (newest report)" : "");
    asof.dateTime = doc.t_utc;
    asof.title = doc.t_utc;
    state.cursor = doc.cursor;
    window.parkmap.cursor = doc.cursor;
    window.parkmap.updates += 1;
    showInfo();
  }

  // -- legend, counts, details -----------------------------------------------------------

  function span(cls, text) {
    const e = document.createElement("span");
    if (cls) e.className = cls;
    if (text !== undefined) e.textContent = text;
    return e;
  }

  function buildLegend() {
    const pal = state.palette;
    const box = document.getElementById("legend");
    box.replaceChildren();
    const scale = span("legend-block");
    scale.append(span("legend-title", "P(occupied)"));
    const bar = span("scale");
    pal.colours.forEach((c, k) => {
      const sw = span("swatch");
      sw.style.background = c;
      const lo = k === 0 ? 0 : pal.p_edges[k - 1];
      const hi = k === pal.p_edges.length ? 1 : pal.p_edges[k];
      sw.title = lo.toFixed(1) + "\u2013" + hi.toFixed(1);
      bar.append(sw);
    });
    const ends = span("scale-ends");
    ends.append(span("", "free 0"), span("", "0.5"), span("", "1 occupied"));
    scale.append(bar, ends);
    const ages = span("legend-block");
    ages.append(span("legend-title", "last seen"));
    const row = span("ages");
    pal.age_opacity.forEach((op, k) => {
      const item = span("age");
      const sw = span("swatch age-swatch");
      sw.style.opacity = String(op);
      item.append(sw, span("", pal.age_labels[k]));
      row.append(item);
    });
    const never = span("age");
    const sw = span("swatch age-swatch never");
    sw.style.opacity = String(pal.unseen_opacity);
    never.append(sw, span("", "never"));
    row.append(never);
    ages.append(row);
    box.append(scale, ages);
  }

  function showCounts(counts, notInMap) {
    const row = (c, tag) => {
      const tr = document.createElement("tr");
      tr.dataset.group = c.group;
      for (const v of [c.group, c.free, c.occupied, c.unseen, c.expected_free.toFixed(1), c.stalls]) {
        const td = document.createElement(tag);
        td.textContent = String(v);
        tr.append(td);
      }
      return tr;
    };
    const table = document.getElementById("counts");
    table.tBodies[0].replaceChildren(...counts.groups.map((c) => row(c, "td")));
    table.tFoot.replaceChildren(row(counts.total, "td"));
    table.caption.textContent =
      "Stalls per lot or street" + (notInMap ? ` (and ${notInMap} reported stalls not in the map)` : "");
  }

  function ago(s) {
    if (s < 90) return Math.round(s) + " s";
    if (s < 5400) return Math.round(s / 60) + " min";
    if (s < 172800) return (s / 3600).toFixed(1) + " h";
    return Math.round(s / 86400) + " d";
  }

  function showInfo() {
    const id = state.selected || state.hovered;
    const s = id && state.stalls.get(id);
    for (const other of svg.querySelectorAll("path.selected")) other.classList.remove("selected");
    if (!s) { info.hidden = true; return; }
    s.el.classList.add("selected");
    const p = pAt(s, state.t);
    const lines = [
      [s.id, `${s.kind} \u00b7 ${s.group}`],
      [`P(occupied) ${p.toFixed(2)}`, p >= 0.5 ? "likely occupied" : "likely free"],
    ];
    if (s.t0 === null) lines.push(["never observed", `the prior, ${s.prior.toFixed(2)}`]);
    else {
      const seen = new Date(s.t0 * 1000).toLocaleTimeString();
      lines.push([`last seen ${seen}`, `${ago(Math.max(state.t - s.t0, 0))} ago`]);
      lines.push([`by ${s.veh ?? "?"}`, `${s.n} observation${s.n === 1 ? "" : "s"}`]);
    }
    info.replaceChildren(
      ...lines.map(([a, b], k) => {
        const d = document.createElement("div");
        const strong = k === 0 ? document.createElement("b") : span("");
        strong.textContent = a;
        d.append(strong, span("muted", " " + b));
        return d;
      })
    );
    info.dataset.id = s.id;
    info.hidden = false;
  }

  // -- pan and zoom (mouse, wheel, touch) ------------------------------------------------

  function setView(v) {
    state.view = v;
    svg.setAttribute("viewBox", `${v.x} ${v.y} ${v.w} ${v.h}`);
  }

  function zoomAt(f, ux, uy) {
    const v = state.view;
    const b = state.bounds;
    const w = Math.min(Math.max(v.w * f, 5), b.w * 4);
    f = w / v.w;
    setView({ x: ux - (ux - v.x) * f, y: uy - (uy - v.y) * f, w: v.w * f, h: v.h * f });
  }

  function toUser(m, x, y) {
    const p = new DOMPoint(x, y).matrixTransform(m);
    return [p.x, p.y];
  }

  const pointers = new Map();
  let gesture = null;

  function startGesture() {
    const m = svg.getScreenCTM().inverse();
    const pts = [...pointers.values()].map((p) => toUser(m, p.x, p.y));
    gesture = { m, view: { ...state.view }, pts, moved: gesture ? gesture.moved : false };
  }

  svg.addEventListener("pointerdown", (e) => {
    pointers.set(e.pointerId, { x: e.clientX, y: e.clientY, x0: e.clientX, y0: e.clientY });
    svg.setPointerCapture(e.pointerId);
    gesture = null;
    startGesture();
  });

  svg.addEventListener("pointermove", (e) => {
    const p = pointers.get(e.pointerId);
    if (!p) {
      if (e.pointerType === "mouse") {
        const t = e.target.closest && e.target.closest("path.stall");
        const id = t ? t.dataset.id : null;
        if (id !== state.hovered) { state.hovered = id; showInfo(); }
      }
      return;
    }
    p.x = e.clientX; p.y = e.clientY;
    if (Math.hypot(p.x - p.x0, p.y - p.y0) > 6) gesture.moved = true;
    const pts = [...pointers.values()].map((q) => toUser(gesture.m, q.x, q.y));
    const v0 = gesture.view;
    if (pts.length === 1) {
      const [[x, y]] = pts;
      const [[sx, sy]] = gesture.pts;
      setView({ ...v0, x: v0.x - (x - sx), y: v0.y - (y - sy) });
    } else if (pts.length >= 2 && gesture.pts.length >= 2) {
      const d0 = Math.hypot(gesture.pts[0][0] - gesture.pts[1][0], gesture.pts[0][1] - gesture.pts[1][1]);
      const d = Math.hypot(pts[0][0] - pts[1][0], pts[0][1] - pts[1][1]);
      if (d < 1e-6) return;
      const f = d0 / d;
      const m0 = [(gesture.pts[0][0] + gesture.pts[1][0]) / 2, (gesture.pts[0][1] + gesture.pts[1][1]) / 2];
      const m = [(pts[0][0] + pts[1][0]) / 2, (pts[0][1] + pts[1][1]) / 2];
      setView({
        x: m0[0] - (m[0] - v0.x) * f,
        y: m0[1] - (m[1] - v0.y) * f,
        w: v0.w * f,
        h: v0.h * f,
      });
    }
  });

  function endPointer(e) {
    if (!pointers.has(e.pointerId)) return;
    const tap = gesture && !gesture.moved && pointers.size === 1;
    pointers.delete(e.pointerId);
    if (tap && e.type === "pointerup") {
      const t = e.target.closest && e.target.closest("path.stall");
      const hit = t || document.elementFromPoint(e.clientX, e.clientY);
      const stall = hit && hit.closest ? hit.closest("path.stall") : null;
      state.selected = stall ? stall.dataset.id : null;
      showInfo();
    }
    gesture = null;
    if (pointers.size) startGesture();
  }
  svg.addEventListener("pointerup", endPointer);
  svg.addEventListener("pointercancel", endPointer);
  svg.addEventListener("pointerleave", () => {
    if (state.hovered) { state.hovered = null; showInfo(); }
  });

  svg.addEventListener(
    "wheel",
    (e) => {
      e.preventDefault();
      const [ux, uy] = toUser(svg.getScreenCTM().inverse(), e.clientX, e.clientY);
      zoomAt(Math.exp(Math.sign(e.deltaY) * 0.2), ux, uy);
    },
    { passive: false }
  );

  function zoomCentre(f) {
    const v = state.view;
    if (v) zoomAt(f, v.x + v.w / 2, v.y + v.h / 2);
  }
  document.getElementById("zoom-in").addEventListener("click", () => zoomCentre(1 / 1.6));
  document.getElementById("zoom-out").addEventListener("click", () => zoomCentre(1.6));
  document.getElementById("zoom-fit").addEventListener("click", () => {
    if (state.bounds) setView({ ...state.bounds });
  });

  // -- following the map -----------------------------------------------------------------

  function setStatus(text, cls) {
    const s = document.getElementById("status");
    s.textContent = text;
    s.className = "status " + cls;
  }

  async function poll() {
    try {
      const q = state.cursor ? "?since=" + encodeURIComponent(state.cursor) : "";
      const r = await fetch("view.json" + q, { cache: "no-store" });
      if (r.status === 400 && state.cursor) {
        state.cursor = null; // a cursor the service no longer knows: load everything
        throw new Error("stale cursor");
      }
      if (!r.ok) throw new Error("HTTP " + r.status);
      apply(await r.json());
      setStatus("live", "live");
    } catch (err) {
      setStatus("offline, retrying", "offline");
    } finally {
      setTimeout(poll, POLL_MS);
    }
  }
  poll();
})();
