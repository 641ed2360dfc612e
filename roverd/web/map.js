// roverd page, the live map: paths, poses, covariance, sonar and GPS from state documents, drawn on a canvas.
// Frames (REP-105): each estimate is kept in its own frame and placed in one display frame when drawn, as rviz
// does: the map frame (ENU) when the state has a global estimate, else the odom frame. Screen: x right, y up.
// Under the track: OpenStreetMap-style tiles when the global estimate has a lat/lon (a datum) and the tile server
// answers, the metric grid otherwise (no data connection, no datum, tiles switched off).
'use strict';

window.RoverMap = (function () {
  const PATH_STEP_M = 0.02;        // add a path point only after this much movement
  const MAX_PATH_POINTS = 20000;   // then halve the path's resolution
  const MAX_GPS_FIXES = 5000;
  const JUMP_RESET_M = 50;         // a pose jump this large means the daemon restarted: old paths would mislead
  const EARTH_RADIUS_M = 6371008.8;
  const NO_ECHO_BEAM_M = 3.0;      // how long to draw the beam when the sonar heard nothing
  // Web Mercator tiles (the OSM "slippy map" scheme): 256 px squares, 2^z of them across the world
  const TILE_PX = 256;
  const MERCATOR_M_PER_PX_Z0 = 2 * Math.PI * 6378137 / TILE_PX;  // ground metres per tile pixel at z 0, equator
  const MAX_TILE_ZOOM = 19;        // the deepest zoom of tile.openstreetmap.org's standard layer
  const MIN_TILE_ZOOM = 2;
  const MAX_TILES_PER_VIEW = 48;   // a bigger view (very zoomed out) draws the grid instead
  const TILE_CACHE_SIZE = 400;     // decoded tiles kept in memory: a parking lot at two or three zoom levels
  const MAX_TILES_LOADING = 6;     // parallel requests, the browser's per-host limit
  const TILE_RETRY_MS = 30000;     // after a failed tile, ask the server again only after this long

  function num(v) { return typeof v === 'number' && Number.isFinite(v) ? v : null; }
  function obj(v) { return v !== null && typeof v === 'object' && !Array.isArray(v) ? v : null; }
  function pick(o, ...keys) {
    let cur = o;
    for (const k of keys) {
      if (cur === null || typeof cur !== 'object') return null;
      cur = cur[k];
    }
    return cur === undefined ? null : cur;
  }
  function pose(o) {
    const x = num(pick(o, 'x')), y = num(pick(o, 'y'));
    return x === null || y === null ? null : { x: x, y: y, yaw: num(pick(o, 'yaw')) || 0 };
  }
  function cov2(c) {
    // a valid [[sxx, sxy], [sxy, syy]] as [sxx, sxy, syy]; anything else is not drawn
    if (!Array.isArray(c) || c.length !== 2 || !Array.isArray(c[0]) || !Array.isArray(c[1])) return null;
    const a = num(c[0][0]), b = num(c[0][1]), d = num(c[1][1]);
    return a === null || b === null || d === null ? null : [a, b, d];
  }

  // ---------------------------------------------------------------- SE(2): T maps child-frame points into parent
  function se2(x, y, yaw) { return { x: x, y: y, yaw: yaw, c: Math.cos(yaw), s: Math.sin(yaw) }; }
  const IDENTITY = se2(0, 0, 0);
  function apply(T, x, y) { return [T.x + T.c * x - T.s * y, T.y + T.s * x + T.c * y]; }
  function compose(A, B) { const p = apply(A, B.x, B.y); return se2(p[0], p[1], A.yaw + B.yaw); }
  function inverse(T) { return se2(-(T.c * T.x + T.s * T.y), T.s * T.x - T.c * T.y, -T.yaw); }
  function applyPose(T, p) { if (!p) return null; const q = apply(T, p.x, p.y); return { x: q[0], y: q[1], yaw: p.yaw + T.yaw }; }
  function rotateCov(T, cov) {
    if (!cov) return null;
    const [a, b, d] = cov, c = T.c, s = T.s;  // R C R^T
    return [c * c * a - 2 * c * s * b + s * s * d, c * s * a + (c * c - s * s) * b - c * s * d,
            s * s * a + 2 * c * s * b + c * c * d];
  }

  function makePath() { return { pts: [], minX: Infinity, minY: Infinity, maxX: -Infinity, maxY: -Infinity }; }
  function pathAdd(path, x, y) {
    const n = path.pts.length;
    if (n > 0 && Math.hypot(x - path.pts[n - 1][0], y - path.pts[n - 1][1]) < PATH_STEP_M) return;
    path.pts.push([x, y]);
    if (path.pts.length > MAX_PATH_POINTS) path.pts = path.pts.filter((_, i) => i % 2 === 0 || i === path.pts.length - 1);
    path.minX = Math.min(path.minX, x); path.maxX = Math.max(path.maxX, x);
    path.minY = Math.min(path.minY, y); path.maxY = Math.max(path.maxY, y);
  }

  // Equirectangular east/north metres of (lat, lon) from (lat0, lon0): fine over a few km.
  function enu(lat0, lon0, lat, lon) {
    const k = Math.PI / 180 * EARTH_RADIUS_M;
    return [(lon - lon0) * k * Math.cos(lat0 * Math.PI / 180), (lat - lat0) * k];
  }

  // ---------------------------------------------------------------- the world model
  function World() { this.clear(); this.lastT = null; }
  World.prototype.clear = function () {
    this.odom = makePath();    // odom frame
    this.map = makePath();     // map frame
    this.truth = makePath();   // simulator world frame
    this.gps = [];             // {e, n, acc}: ENU metres from gpsAnchor
    this.gpsAnchor = null;     // {lat, lon} of the first fix
    this.gpsPlace = null;      // where the anchor sits when no map lat/lon: {frame, T}
    this.lastGpsKey = null;
    // Simulator truth is in the sim's world frame, whose origin is not the estimates'. Compare from the same
    // start: map <- world by translation only (both are ENU), odom <- world as a full SE(2) (odom x may be the
    // initial heading), each fixed at the first state that has both poses.
    this.truthAlign = { map: null, odom: null };
    this.pose = { odom: null, map: null, truth: null };
    this.cov = { odom: null, map: null };
    this.mapRef = null;        // the map estimate's lat/lon <-> x/y pair
    this.scan = [];            // odom-frame points
    this.beam = null;          // {x, y, yaw, range} in the odom frame
  };

  World.prototype.add = function (s) {
    const t = num(s.t);
    const odom = pose(obj(s.odom)), map = pose(obj(s.map)), truth = pose(pick(s, 'sim', 'truth'));
    const prev = this.pose.odom;
    if ((t !== null && this.lastT !== null && t < this.lastT - 1) ||
        (odom && prev && Math.hypot(odom.x - prev.x, odom.y - prev.y) > JUMP_RESET_M)) this.clear();
    this.lastT = t;
    this.pose = { odom: odom, map: map, truth: truth };
    this.cov = { odom: cov2(pick(s, 'odom', 'cov_xy')), map: cov2(pick(s, 'map', 'cov_xy')) };
    const mlat = num(pick(s, 'map', 'lat')), mlon = num(pick(s, 'map', 'lon'));
    this.mapRef = map && mlat !== null && mlon !== null ? { lat: mlat, lon: mlon, x: map.x, y: map.y } : null;
    if (odom) pathAdd(this.odom, odom.x, odom.y);
    if (map) pathAdd(this.map, map.x, map.y);
    if (truth) pathAdd(this.truth, truth.x, truth.y);
    if (truth && map && !this.truthAlign.map) this.truthAlign.map = se2(map.x - truth.x, map.y - truth.y, 0);
    if (truth && odom && !this.truthAlign.odom) {
      this.truthAlign.odom = compose(se2(odom.x, odom.y, odom.yaw), inverse(se2(truth.x, truth.y, truth.yaw)));
    }
    this.addScan(obj(s.sonar), odom);
    this.addGps(obj(s.gps));
  };

  World.prototype.addScan = function (sonar, odom) {
    this.scan = [];
    this.beam = null;
    if (!sonar || !odom) return;
    // bearings and ranges are relative to the rover: place them with the odom pose of the same state
    for (const p of Array.isArray(sonar.scan) ? sonar.scan : []) {
      if (!Array.isArray(p)) continue;
      const b = num(p[0]), r = num(p[1]);
      if (b === null || r === null || r <= 0) continue;
      this.scan.push([odom.x + r * Math.cos(odom.yaw + b), odom.y + r * Math.sin(odom.yaw + b)]);
    }
    const a = num(sonar.angle_deg);
    if (a !== null) this.beam = { x: odom.x, y: odom.y, yaw: odom.yaw + a * Math.PI / 180, range: num(sonar.range_m) };
  };

  World.prototype.addGps = function (gps) {
    if (!gps) return;
    const lat = num(gps.lat), lon = num(gps.lon);
    if (lat === null || lon === null) return;
    const key = String(num(gps.t) !== null ? gps.t : lat + ',' + lon);
    if (key === this.lastGpsKey) return;
    this.lastGpsKey = key;
    if (!this.gpsAnchor) this.gpsAnchor = { lat: lat, lon: lon };
    const en = enu(this.gpsAnchor.lat, this.gpsAnchor.lon, lat, lon);
    this.gps.push({ e: en[0], n: en[1], acc: num(gps.accuracy_m) });
    if (this.gps.length > MAX_GPS_FIXES) this.gps.shift();
    const frame = this.displayFrame();
    if (!this.mapRef && (!this.gpsPlace || this.gpsPlace.frame !== frame)) {
      // No lat/lon on the global estimate: put this fix where the rover is now, with east along the frame's
      // x axis (map frames are ENU; odom is rotated from ENU by the truth alignment when the simulator tells us).
      const here = frame === 'map' ? this.pose.map : this.pose.odom;
      const rot = frame === 'odom' && this.truthAlign.odom ? this.truthAlign.odom.yaw : 0;
      if (here) {
        const R = se2(0, 0, rot), p = apply(R, en[0], en[1]);
        this.gpsPlace = { frame: frame, T: se2(here.x - p[0], here.y - p[1], rot) };
      }
    }
  };

  World.prototype.displayFrame = function () { return this.pose.map ? 'map' : 'odom'; };

  // Transforms into the display frame, for the current state.
  World.prototype.transforms = function () {
    const frame = this.displayFrame();
    const o = this.pose.odom, m = this.pose.map;
    // map <- odom from the two estimates of the same instant (REP-105's map -> odom transform)
    const odom = frame === 'map' && o ? compose(se2(m.x, m.y, m.yaw), inverse(se2(o.x, o.y, o.yaw))) : IDENTITY;
    const truth = this.truthAlign[frame] || IDENTITY;
    let gps = null;
    if (this.gpsAnchor && frame === 'map' && this.mapRef) {
      const en = enu(this.gpsAnchor.lat, this.gpsAnchor.lon, this.mapRef.lat, this.mapRef.lon);
      gps = se2(this.mapRef.x - en[0], this.mapRef.y - en[1], 0);
    } else if (this.gpsPlace && this.gpsPlace.frame === frame) gps = this.gpsPlace.T;
    return { frame: frame, odom: odom, truth: truth, gps: gps };
  };

  World.prototype.bounds = function (T) {
    let minX = Infinity, minY = Infinity, maxX = -Infinity, maxY = -Infinity;
    const grow = (p) => { minX = Math.min(minX, p[0]); maxX = Math.max(maxX, p[0]); minY = Math.min(minY, p[1]); maxY = Math.max(maxY, p[1]); };
    const box = (path, tf) => {
      if (!path.pts.length) return;
      for (const [x, y] of [[path.minX, path.minY], [path.maxX, path.minY], [path.minX, path.maxY], [path.maxX, path.maxY]]) grow(apply(tf, x, y));
    };
    box(this.odom, T.odom); box(this.map, IDENTITY); box(this.truth, T.truth);
    if (T.gps) for (const g of this.gps) grow(apply(T.gps, g.e, g.n));
    for (const q of this.scan) grow(apply(T.odom, q[0], q[1]));
    if (this.pose.odom) grow(apply(T.odom, this.pose.odom.x, this.pose.odom.y));
    if (this.pose.map) grow([this.pose.map.x, this.pose.map.y]);
    if (this.pose.truth) grow(apply(T.truth, this.pose.truth.x, this.pose.truth.y));
    return Number.isFinite(minX) ? { minX: minX, minY: minY, maxX: maxX, maxY: maxY } : null;
  };

  // ---------------------------------------------------------------- the view: auto-fit, wheel/pinch zoom, drag pan
  function create(canvas, options) {
    const ctx = canvas.getContext('2d');
    const world = new World();
    const view = { cx: 0, cy: 0, scale: 40, auto: true };  // scale: CSS px per metre
    const colors = options.colors;
    let cssW = 300, cssH = 200, dirty = true, hasState = false, lastTileStatus = null;

    function resize() {
      const r = canvas.getBoundingClientRect();
      const dpr = window.devicePixelRatio || 1;
      cssW = Math.max(1, r.width); cssH = Math.max(1, r.height);
      const w = Math.round(cssW * dpr), h = Math.round(cssH * dpr);
      if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
      dirty = true;
    }
    if (window.ResizeObserver) new ResizeObserver(resize).observe(canvas);
    window.addEventListener('resize', resize);
    resize();

    function setAuto(on) { view.auto = on; if (options.onAuto) options.onAuto(on); dirty = true; }
    canvas.addEventListener('dblclick', () => setAuto(true));

    function fitTarget(T) {
      const b = world.bounds(T);
      if (!b) return { cx: 0, cy: 0, scale: Math.min(cssW, cssH) / 6 };
      const pad = 1.0, minSpan = 4.0;  // metres: the rover and a bit around it
      const spanX = Math.max(b.maxX - b.minX + 2 * pad, minSpan), spanY = Math.max(b.maxY - b.minY + 2 * pad, minSpan);
      return { cx: (b.minX + b.maxX) / 2, cy: (b.minY + b.maxY) / 2, scale: Math.min(cssW / spanX, cssH / spanY) };
    }

    function zoomAt(px, py, factor) {
      const wx = view.cx + (px - cssW / 2) / view.scale, wy = view.cy - (py - cssH / 2) / view.scale;
      view.scale = Math.max(0.05, Math.min(2000, view.scale * factor));
      view.cx = wx - (px - cssW / 2) / view.scale;
      view.cy = wy + (py - cssH / 2) / view.scale;
      setAuto(false);
    }
    canvas.addEventListener('wheel', (e) => {
      e.preventDefault();
      const r = canvas.getBoundingClientRect();
      zoomAt(e.clientX - r.left, e.clientY - r.top, Math.exp(-e.deltaY * 0.0015));
    }, { passive: false });

    const pointers = new Map();
    let pinchPx = null;
    canvas.addEventListener('pointerdown', (e) => {
      try { canvas.setPointerCapture(e.pointerId); } catch (err) { /* synthetic pointer */ }
      pointers.set(e.pointerId, { x: e.clientX, y: e.clientY });
      pinchPx = null;
    });
    canvas.addEventListener('pointermove', (e) => {
      const prev = pointers.get(e.pointerId);
      if (!prev) return;
      pointers.set(e.pointerId, { x: e.clientX, y: e.clientY });
      const pts = [...pointers.values()];
      if (pts.length === 1) {
        if (e.clientX === prev.x && e.clientY === prev.y) return;
        view.cx -= (e.clientX - prev.x) / view.scale;
        view.cy += (e.clientY - prev.y) / view.scale;
        setAuto(false);
      } else if (pts.length === 2) {
        const dist = Math.hypot(pts[0].x - pts[1].x, pts[0].y - pts[1].y);
        if (pinchPx && dist > 0) {
          const r = canvas.getBoundingClientRect();
          zoomAt((pts[0].x + pts[1].x) / 2 - r.left, (pts[0].y + pts[1].y) / 2 - r.top, dist / pinchPx);
        }
        pinchPx = dist;
      }
      dirty = true;
    });
    for (const type of ['pointerup', 'pointercancel']) {
      canvas.addEventListener(type, (e) => { pointers.delete(e.pointerId); pinchPx = null; });
    }

    // ---------------------------------------------------------------- the tile layer
    // Tiles live in memory (a Map used as an LRU) and in the browser's HTTP cache; the page never asks for a tile
    // without a datum, while switched off, while the browser says it is offline, or within TILE_RETRY_MS of a
    // failed tile. Fetched with CORS so the canvas stays readable (tile.openstreetmap.org allows it) and with
    // only the page's origin as the Referer (the tile usage policy asks for one; the path carries nothing).
    const tiles = {
      template: options.tileUrl || null,
      on: options.tilesOn !== false,
      cache: new Map(),     // "z/x/y" -> {img, state: 'loading'|'ok'|'failed', at}
      loading: 0,
      failedAt: -Infinity,
      requested: 0,

      url(z, x, y) {
        return this.template.replace('{z}', String(z)).replace('{x}', String(x)).replace('{y}', String(y));
      },
      get(z, x, y, now) {
        const key = z + '/' + x + '/' + y;
        let e = this.cache.get(key);
        if (e) {
          this.cache.delete(key); this.cache.set(key, e);  // most recently used last
          if (e.state !== 'failed' || now - e.at < TILE_RETRY_MS) return e;
          this.cache.delete(key);
        }
        if (this.loading >= MAX_TILES_LOADING || now - this.failedAt < TILE_RETRY_MS ||
            navigator.onLine === false) return null;
        const img = new Image();
        e = { img: img, state: 'loading', at: now };
        img.crossOrigin = 'anonymous';
        img.referrerPolicy = 'origin';
        img.decoding = 'async';
        img.onload = () => { this.loading -= 1; e.state = 'ok'; dirty = true; };
        img.onerror = () => {
          this.loading -= 1; e.state = 'failed'; e.at = performance.now(); this.failedAt = e.at; dirty = true;
        };
        this.loading += 1;
        this.requested += 1;
        img.src = this.url(z, x, y);
        this.cache.set(key, e);
        while (this.cache.size > TILE_CACHE_SIZE) this.cache.delete(this.cache.keys().next().value);
        return e;
      },
      // Draws the tiles under the view; returns 'shown', 'unavailable' (none could be drawn), 'nodatum' or 'off'.
      draw(ref) {
        if (!this.on || !this.template) return 'off';
        if (!ref) return 'nodatum';
        const coslat = Math.cos(ref.lat * Math.PI / 180);
        // the map frame is ENU: metres east/north of the reference pose to lat/lon (equirectangular, fine over km)
        const toLat = (y) => ref.lat + (y - ref.y) / EARTH_RADIUS_M * 180 / Math.PI;
        const toLon = (x) => ref.lon + (x - ref.x) / (EARTH_RADIUS_M * coslat) * 180 / Math.PI;
        const toY = (lat) => ref.y + (lat - ref.lat) * Math.PI / 180 * EARTH_RADIUS_M;
        const toX = (lon) => ref.x + (lon - ref.lon) * Math.PI / 180 * EARTH_RADIUS_M * coslat;
        // one tile pixel per CSS pixel, about
        const z = Math.max(MIN_TILE_ZOOM, Math.min(MAX_TILE_ZOOM,
          Math.round(Math.log2(MERCATOR_M_PER_PX_Z0 * coslat * view.scale))));
        const n = Math.pow(2, z);
        const tileX = (lon) => (lon + 180) / 360 * n;
        const tileY = (lat) => { const r = lat * Math.PI / 180; return (1 - Math.log(Math.tan(r) + 1 / Math.cos(r)) / Math.PI) / 2 * n; };
        const lonOf = (tx) => tx / n * 360 - 180;
        const latOf = (ty) => Math.atan(Math.sinh(Math.PI * (1 - 2 * ty / n))) * 180 / Math.PI;
        const x0 = view.cx - cssW / 2 / view.scale, x1 = view.cx + cssW / 2 / view.scale;
        const y0 = view.cy - cssH / 2 / view.scale, y1 = view.cy + cssH / 2 / view.scale;
        const tx0 = Math.floor(tileX(toLon(x0))), tx1 = Math.floor(tileX(toLon(x1)));
        const ty0 = Math.max(0, Math.floor(tileY(toLat(y1)))), ty1 = Math.min(n - 1, Math.floor(tileY(toLat(y0))));
        if (!(tx1 >= tx0 && ty1 >= ty0) || (tx1 - tx0 + 1) * (ty1 - ty0 + 1) > MAX_TILES_PER_VIEW) return 'unavailable';
        const now = performance.now();
        let drawn = 0;
        ctx.imageSmoothingEnabled = true;
        for (let ty = ty0; ty <= ty1; ty++) {
          for (let tx = tx0; tx <= tx1; tx++) {
            const e = this.get(z, ((tx % n) + n) % n, ty, now);
            if (!e || e.state !== 'ok') continue;
            // the tile's north-west and south-east corners on the screen (Mercator is conformal: a rectangle)
            const left = sx(toX(lonOf(tx))), right = sx(toX(lonOf(tx + 1)));
            const top = sy(toY(latOf(ty))), bottom = sy(toY(latOf(ty + 1)));
            // half a pixel of overlap hides the seams between tiles
            ctx.drawImage(e.img, left - 0.25, top - 0.25, right - left + 0.5, bottom - top + 0.5);
            drawn += 1;
          }
        }
        return drawn > 0 ? 'shown' : 'unavailable';
      },
    };
    window.addEventListener('online', () => { tiles.failedAt = -Infinity; dirty = true; });

    // ---------------------------------------------------------------- drawing
    const sx = (x) => cssW / 2 + (x - view.cx) * view.scale;
    const sy = (y) => cssH / 2 - (y - view.cy) * view.scale;

    function niceStep(m) {
      const p = Math.pow(10, Math.floor(Math.log10(m))), f = m / p;
      return (f < 1.5 ? 1 : f < 3.5 ? 2 : f < 7.5 ? 5 : 10) * p;
    }

    function drawGrid(step) {
      const x0 = view.cx - cssW / 2 / view.scale, x1 = view.cx + cssW / 2 / view.scale;
      const y0 = view.cy - cssH / 2 / view.scale, y1 = view.cy + cssH / 2 / view.scale;
      if ((x1 - x0) / step > 200 || (y1 - y0) / step > 200) return;
      ctx.lineWidth = 1;
      ctx.strokeStyle = '#e6e9ed';
      ctx.beginPath();
      for (let x = Math.ceil(x0 / step) * step; x <= x1; x += step) { ctx.moveTo(sx(x), 0); ctx.lineTo(sx(x), cssH); }
      for (let y = Math.ceil(y0 / step) * step; y <= y1; y += step) { ctx.moveTo(0, sy(y)); ctx.lineTo(cssW, sy(y)); }
      ctx.stroke();
    }

    function drawAxes() {
      // the display frame's origin: x axis red, y axis green, 1 m long (as rviz draws frames)
      ctx.lineWidth = 2;
      ctx.strokeStyle = 'rgba(207,34,46,0.5)';
      ctx.beginPath(); ctx.moveTo(sx(0), sy(0)); ctx.lineTo(sx(1), sy(0)); ctx.stroke();
      ctx.strokeStyle = 'rgba(26,127,55,0.5)';
      ctx.beginPath(); ctx.moveTo(sx(0), sy(0)); ctx.lineTo(sx(0), sy(1)); ctx.stroke();
    }

    function drawPath(path, T, stroke, dash) {
      const pts = path.pts;
      if (pts.length < 2) return;
      ctx.strokeStyle = stroke;
      ctx.lineWidth = 2;
      ctx.setLineDash(dash || []);
      ctx.beginPath();
      for (let i = 0; i < pts.length; i++) {
        const p = apply(T, pts[i][0], pts[i][1]);
        if (i === 0) ctx.moveTo(sx(p[0]), sy(p[1])); else ctx.lineTo(sx(p[0]), sy(p[1]));
      }
      ctx.stroke();
      ctx.setLineDash([]);
    }

    function drawArrow(p, fill, alpha) {
      if (!p) return;
      // about the rover's size (0.4 m) but always visible and never hiding the paths around it
      const len = Math.max(16, Math.min(34, 0.4 * view.scale)), half = len * 0.32;
      const x = sx(p.x), y = sy(p.y), c = Math.cos(p.yaw), s = -Math.sin(p.yaw);  // screen y points down
      ctx.globalAlpha = alpha;
      ctx.fillStyle = fill;
      ctx.strokeStyle = '#fff';
      ctx.lineWidth = 1.5;
      ctx.beginPath();
      ctx.moveTo(x + c * len * 0.6, y + s * len * 0.6);
      ctx.lineTo(x - c * len * 0.4 - s * half, y - s * len * 0.4 + c * half);
      ctx.lineTo(x - c * len * 0.15, y - s * len * 0.15);
      ctx.lineTo(x - c * len * 0.4 + s * half, y - s * len * 0.4 - c * half);
      ctx.closePath();
      ctx.fill();
      ctx.stroke();
      ctx.globalAlpha = 1;
    }

    function drawEllipse(p, cov, stroke) {
      if (!p || !cov) return;
      const [a, b, d] = cov;
      // eigen-decomposition of the symmetric 2x2 covariance; radii at 2 sigma
      const mean = (a + d) / 2, diff = Math.sqrt(Math.max(0, ((a - d) / 2) ** 2 + b * b));
      const r1 = 2 * Math.sqrt(Math.max(0, mean + diff)) * view.scale;
      const r2 = 2 * Math.sqrt(Math.max(0, mean - diff)) * view.scale;
      const theta = 0.5 * Math.atan2(2 * b, a - d);
      if (!(r1 > 0.5) || !Number.isFinite(r1) || !Number.isFinite(r2)) return;
      // even its short axis far longer than the screen: the outline lies off the screen (its centre, the pose, is on it)
      if (r2 > 10 * Math.hypot(cssW, cssH)) return;
      // an outline only: the uncertainty of dead reckoning grows without bound, and a filled ellipse would end
      // up tinting the whole map
      ctx.strokeStyle = stroke;
      ctx.lineWidth = 1.5;
      ctx.setLineDash([6, 4]);
      ctx.globalAlpha = 0.8;
      ctx.beginPath();
      ctx.ellipse(sx(p.x), sy(p.y), r1, Math.max(r2, 0.5), -theta, 0, 2 * Math.PI);  // minus: screen y is down
      ctx.stroke();
      ctx.setLineDash([]);
      ctx.globalAlpha = 1;
    }

    function drawGps(T) {
      if (!T) return;
      ctx.fillStyle = colors.gps;
      ctx.globalAlpha = 0.7;
      for (const g of world.gps) {
        const p = apply(T, g.e, g.n);
        ctx.beginPath(); ctx.arc(sx(p[0]), sy(p[1]), 3, 0, 2 * Math.PI); ctx.fill();
      }
      const last = world.gps[world.gps.length - 1];
      if (last && last.acc !== null && last.acc > 0) {
        const p = apply(T, last.e, last.n);
        ctx.strokeStyle = colors.gps; ctx.lineWidth = 1; ctx.setLineDash([3, 3]); ctx.globalAlpha = 0.35;
        ctx.beginPath(); ctx.arc(sx(p[0]), sy(p[1]), last.acc * view.scale, 0, 2 * Math.PI); ctx.stroke();
        ctx.setLineDash([]);
      }
      ctx.globalAlpha = 1;
    }

    function drawSonar(T) {
      const beam = world.beam;
      if (beam) {
        const r = beam.range !== null ? beam.range : NO_ECHO_BEAM_M;
        const a = apply(T, beam.x, beam.y), b = apply(T, beam.x + r * Math.cos(beam.yaw), beam.y + r * Math.sin(beam.yaw));
        ctx.strokeStyle = colors.scan; ctx.globalAlpha = beam.range !== null ? 0.5 : 0.15; ctx.lineWidth = 1;
        ctx.beginPath(); ctx.moveTo(sx(a[0]), sy(a[1])); ctx.lineTo(sx(b[0]), sy(b[1])); ctx.stroke();
        ctx.globalAlpha = 1;
      }
      ctx.fillStyle = colors.scan;
      for (const q of world.scan) {
        const p = apply(T, q[0], q[1]);
        ctx.beginPath(); ctx.arc(sx(p[0]), sy(p[1]), 3, 0, 2 * Math.PI); ctx.fill();
      }
    }

    function drawScaleBar(step, frame) {
      let bar = step;
      while (bar * view.scale < 60) bar *= 2;
      while (bar * view.scale > cssW / 3 && bar > 1e-3) bar /= 2;
      const px = bar * view.scale, x = 12, y = cssH - 14;
      ctx.fillStyle = 'rgba(255,255,255,0.85)';
      ctx.fillRect(x - 6, y - 20, px + 12, 28);
      ctx.strokeStyle = '#1b1f24';
      ctx.lineWidth = 2;
      ctx.beginPath();
      ctx.moveTo(x, y - 6); ctx.lineTo(x, y); ctx.lineTo(x + px, y); ctx.lineTo(x + px, y - 6);
      ctx.stroke();
      ctx.fillStyle = '#1b1f24';
      ctx.font = '12px system-ui, sans-serif';
      ctx.textAlign = 'center';
      ctx.fillText(bar >= 1 ? (+bar.toFixed(1)) + ' m' : Math.round(bar * 100) + ' cm', x + px / 2, y - 8);
      ctx.textAlign = 'right';
      ctx.fillStyle = '#5a6470';
      // the map frame is ENU; the odom frame's x is wherever the rover faced at start
      ctx.fillText(frame === 'map' ? 'frame map · N↑ E→' : 'frame odom · x→ y↑', cssW - 10, cssH - 10);
      ctx.textAlign = 'left';
    }

    function render() {
      const dpr = canvas.width / cssW;
      ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
      const T = world.transforms();
      if (view.auto) {
        const t = fitTarget(T), k = 0.25;
        // ease towards the fitted view so that new sonar points don't make the map jump
        view.cx += (t.cx - view.cx) * k; view.cy += (t.cy - view.cy) * k;
        view.scale *= Math.pow(t.scale / view.scale, k);
        if (Math.abs(t.cx - view.cx) * view.scale > 0.5 || Math.abs(t.cy - view.cy) * view.scale > 0.5 ||
            Math.abs(t.scale / view.scale - 1) > 0.002) dirty = true;
      }
      ctx.clearRect(0, 0, cssW, cssH);
      const step = niceStep(80 / view.scale);
      drawGrid(step);
      const shown = tiles.draw(T.frame === 'map' ? world.mapRef : null);  // over the grid: a missing tile shows it
      drawAxes();
      drawGps(T.gps);
      drawPath(world.truth, T.truth, colors.truth, [6, 4]);
      drawPath(world.odom, T.odom, colors.odom);
      drawPath(world.map, IDENTITY, colors.map);
      drawSonar(T.odom);
      drawEllipse(world.pose.map, world.cov.map, colors.map);
      drawEllipse(applyPose(T.odom, world.pose.odom), rotateCov(T.odom, world.cov.odom), colors.odom);
      drawArrow(applyPose(T.truth, world.pose.truth), colors.truth, 0.6);
      drawArrow(applyPose(T.odom, world.pose.odom), colors.odom, 1);
      drawArrow(world.pose.map, colors.map, 0.95);
      if (!hasState) {
        ctx.fillStyle = '#5a6470'; ctx.font = '14px system-ui, sans-serif'; ctx.textAlign = 'center';
        ctx.fillText('waiting for state…', cssW / 2, cssH / 2 - 20);
        ctx.textAlign = 'left';
      }
      drawScaleBar(step, T.frame);
      if (shown !== lastTileStatus) { lastTileStatus = shown; if (options.onTiles) options.onTiles(shown); }
    }

    return {
      add(state) { world.add(state); hasState = true; dirty = true; },
      clear() { world.clear(); dirty = true; },
      fit() { setAuto(true); },
      // the tile layer: switch it on or off; how many tiles it has asked the server for
      setTiles(on) { tiles.on = !!on; dirty = true; },
      tileRequests() { return tiles.requested; },
      hasTruth() { return world.truth.pts.length > 0 || world.pose.truth !== null; },
      frame() { return world.displayFrame(); },
      // Draw when something changed; returns true when it drew.
      renderIfDirty() { if (!dirty) return false; dirty = false; render(); return true; },
    };
  }

  return { create: create, World: World };
})();
