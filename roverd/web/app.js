// roverd joystick page: WebSocket state in, cmd_vel / estop out, readouts; the map is in map.js. No build step.
// Units: SI inside (m, m/s, rad, rad/s); degrees only where shown to the user. Frames: REP-103 / ENU on the map.
'use strict';

(function () {
  const TOKEN_KEY = 'roverd.token';
  const SETTINGS_KEY = 'roverd.settings';
  const SEND_PERIOD_MS = 50;            // cmd_vel at 20 Hz while a control is held
  const STALE_MS = 2500;                // an open socket with no state for this long is treated as dead
  const BACKOFF_MIN_MS = 500;
  const BACKOFF_MAX_MS = 8000;
  const AUTH_CLOSE_CODE = 4401;         // the server's "bad token" WebSocket close code
  const JOY_DEADZONE = 0.08;            // fraction of the pad radius that reads as zero
  const SENT_LOG_SIZE = 400;
  const DOC_STALE_MS = 1500;            // no state document for this long: the links' last words are old news
  const LINK_STALE_MS = { arduino: 1500, phone: 3000 };  // "connected" but no counter moved: stale (GPS is 1 Hz)
  const LINK_COUNTERS = { arduino: ['frames'], phone: ['imu_samples', 'gps_fixes'] };

  const $ = (id) => document.getElementById(id);

  // ---------------------------------------------------------------- small helpers (never throw on bad input)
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
  function fmt(v, digits, unit) {
    const n = num(v);
    if (n === null) return '—';
    return n.toFixed(digits) + (unit ? ' ' + unit : '');
  }
  function deg(rad) { const n = num(rad); return n === null ? null : n * 180 / Math.PI; }
  // a heading in (-180, 180]: an unwrapped yaw (several turns) says nothing more to the driver
  function headingDeg(rad) { const d = deg(rad); return d === null ? null : 180 - ((((180 - d) % 360) + 360) % 360); }
  function setText(id, text) { const el = $(id); if (el && el.textContent !== text) el.textContent = text; }
  function setAttr(id, name, value) { const el = $(id); if (el && el.getAttribute(name) !== value) el.setAttribute(name, value); }
  function storageGet(store, key) { try { return store.getItem(key); } catch (e) { return null; } }
  function storageSet(store, key, value) { try { store.setItem(key, value); } catch (e) { /* private mode */ } }


  const errors = { count: 0, last: '' };
  function noteError(where, e) {
    errors.count += 1;
    errors.last = where + ': ' + (e && e.message ? e.message : String(e));
    if (errors.count <= 5) console.warn('roverd page', errors.last);
  }

  let noticeTimer = null;
  function notice(text, ms) {
    setText('notice', text);
    clearTimeout(noticeTimer);
    if (text) noticeTimer = setTimeout(() => setText('notice', ''), ms || 4000);
  }

  // ---------------------------------------------------------------- token
  // The token arrives once in the fragment (never sent to the server in a request line or a Referer),
  // then lives in sessionStorage for this tab only and is wiped from the address bar and history.
  // `#tiles=URL` (a template with {z}, {x}, {y}) or `#tiles=off` chooses the map layer and is remembered.
  const fragment = { token: null, tiles: null };
  (function takeFragment() {
    const hash = location.hash.replace(/^#/, '');
    if (!hash) return;
    const params = new URLSearchParams(hash);
    const tok = params.get('token'), tiles = params.get('tiles');
    if (tok === null && tiles === null) return;
    params.delete('token');
    params.delete('tiles');
    const rest = params.toString();
    history.replaceState(null, '', location.pathname + location.search + (rest ? '#' + rest : ''));
    fragment.token = tok === null ? null : tok.trim() || null;
    fragment.tiles = tiles;
  })();
  let token = fragment.token;
  if (token) storageSet(sessionStorage, TOKEN_KEY, token);
  else token = storageGet(sessionStorage, TOKEN_KEY);

  function askToken(reason) {
    const why = $('token-why');
    if (reason) { why.textContent = reason; why.className = 'bad'; }
    else { why.textContent = "The daemon prints the page URL with its token when it starts."; why.className = ''; }
    $('token-overlay').hidden = false;
    $('token-input').value = '';
    $('token-input').focus();
  }
  $('token-form').addEventListener('submit', (e) => {
    e.preventDefault();
    const tok = $('token-input').value.trim();
    if (!tok) return;
    token = tok;
    storageSet(sessionStorage, TOKEN_KEY, token);
    $('token-overlay').hidden = true;
    reconnectNow();
  });
  $('token-cancel').addEventListener('click', () => { $('token-overlay').hidden = true; });
  $('change-token').addEventListener('click', () => askToken(''));

  // ---------------------------------------------------------------- connection
  const conn = { ws: null, status: 'connecting', backoffMs: BACKOFF_MIN_MS, timer: null, lastMsgAt: 0,
                 lastStateAt: 0, msgTimes: [] };

  function setStatus(status, label) {
    conn.status = status;
    document.body.setAttribute('data-conn', status);  // the style greys out stale readouts
    setAttr('conn', 'data-state', status);
    setText('conn', label || status);
  }

  function wsUrl() {
    const url = new URL('api/ws', location.href);
    url.protocol = location.protocol === 'https:' ? 'wss:' : 'ws:';
    url.hash = '';
    url.search = '?token=' + encodeURIComponent(token);
    return url.href;
  }

  function connect() {
    clearTimeout(conn.timer);
    conn.timer = null;
    if (!token) { setStatus('auth', 'no token'); askToken(''); return; }
    setStatus('connecting');
    let ws;
    try { ws = new WebSocket(wsUrl()); } catch (e) { noteError('ws', e); scheduleReconnect(); return; }
    conn.ws = ws;
    let opened = false;
    ws.onopen = () => {
      opened = true;
      conn.backoffMs = BACKOFF_MIN_MS;
      conn.lastMsgAt = performance.now();
      setStatus('live');
    };
    ws.onmessage = (ev) => onMessage(ev.data);
    ws.onerror = () => { /* a close event always follows */ };
    ws.onclose = (ev) => {
      if (conn.ws !== ws) return;  // a socket we already gave up on
      conn.ws = null;
      if (ev.code === AUTH_CLOSE_CODE) { refused(); return; }
      // A refused upgrade (401/403) looks like code 1006 in the browser: ask over HTTP what was wrong.
      if (!opened) probeAuth(); else scheduleReconnect();
    };
  }

  function refused() {
    setStatus('auth', 'token refused');
    askToken('The daemon refused this token. Paste the one from its start-up log.');
  }

  function probeAuth() {
    fetch(new URL('api/state', location.href), { headers: { Authorization: 'Bearer ' + token }, cache: 'no-store' })
      .then((r) => {
        if (r.status === 401) { refused(); return; }
        if (r.ok) notice('WebSocket refused although the token is good: is this Origin allowed (api.allowed_origins)?', 8000);
        scheduleReconnect();
      })
      .catch(() => scheduleReconnect());
  }

  function scheduleReconnect() {
    clearTimeout(conn.timer);
    const delay = conn.backoffMs * (0.8 + 0.4 * Math.random());  // jitter: phones on one Wi-Fi don't sync up
    conn.backoffMs = Math.min(conn.backoffMs * 2, BACKOFF_MAX_MS);
    setStatus('lost', 'lost · retry ' + (delay / 1000).toFixed(1) + ' s');
    conn.timer = setTimeout(connect, delay);
  }

  function dropSocket() {
    const ws = conn.ws;
    conn.ws = null;
    if (ws) {
      ws.onopen = ws.onmessage = ws.onclose = ws.onerror = null;
      try { ws.close(); } catch (e) { /* already closing */ }
    }
  }

  function reconnectNow() {
    dropSocket();
    conn.backoffMs = BACKOFF_MIN_MS;
    connect();
  }

  // A peer that vanished (Wi-Fi gone) never sends a close: give up on a silent socket and dial again.
  setInterval(() => {
    if (conn.ws && conn.ws.readyState === WebSocket.OPEN && performance.now() - conn.lastMsgAt > STALE_MS) {
      dropSocket();
      scheduleReconnect();
    }
  }, 500);
  window.addEventListener('online', () => { if (conn.status === 'lost') reconnectNow(); });

  const sentLog = [];
  function send(msg) {
    const ws = conn.ws;
    if (!ws || ws.readyState !== WebSocket.OPEN) return false;
    try { ws.send(JSON.stringify(msg)); } catch (e) { noteError('send', e); return false; }
    sentLog.push(Object.assign({ at_ms: performance.now() }, msg));
    if (sentLog.length > SENT_LOG_SIZE) sentLog.splice(0, sentLog.length - SENT_LOG_SIZE);
    return true;
  }

  function onMessage(data) {
    let msg;
    try { msg = JSON.parse(data); } catch (e) { return; }
    if (!obj(msg)) return;
    conn.lastMsgAt = performance.now();
    if (msg.type === 'state') {
      conn.lastStateAt = conn.lastMsgAt;
      conn.msgTimes.push(conn.lastMsgAt);
      if (conn.msgTimes.length > 40) conn.msgTimes.shift();
      try { onState(msg); } catch (e) { noteError('state', e); }
    } else if (msg.type === 'error') {
      notice(String(msg.error || 'error') + (msg.detail ? ': ' + JSON.stringify(msg.detail) : ''));
    }
  }

  // ---------------------------------------------------------------- state
  let lastState = null;
  const stateListeners = new Set();
  function estopLatched() {
    return pick(lastState, 'safety', 'estop') === true || pick(lastState, 'mode') === 'estop';
  }

  function onState(s) {
    lastState = s;
    noteLinkCounters(s);
    try { map.add(s); } catch (e) { noteError('map', e); }
    updateEstop();
    if (estopLatched()) drive.inhibited = true;
    else if (demand() === null) drive.inhibited = false;  // released and nothing held: ready at once
    for (const fn of stateListeners) { try { fn(s); } catch (e) { noteError('listener', e); } }
  }

  // ---------------------------------------------------------------- drive: joystick, keys, 20 Hz sender
  const settings = Object.assign({ maxSpeed: 0.5, maxTurn: 1.5, tiles: true, tileUrl: null },
    (() => { try { return JSON.parse(storageGet(localStorage, SETTINGS_KEY) || '{}'); } catch (e) { return {}; } })());
  function saveSettings() { storageSet(localStorage, SETTINGS_KEY, JSON.stringify(settings)); }
  if (fragment.tiles !== null) {
    const t = fragment.tiles.trim();
    if (t === 'off') settings.tiles = false;
    else if (/^https?:\/\/[^\s]+$/.test(t) && ['{z}', '{x}', '{y}'].every((k) => t.includes(k))) {
      settings.tiles = true; settings.tileUrl = t;
      // a link chose where the page sends tile requests (and so roughly where the rover is): say so
      setTimeout(() => notice('map tiles from ' + new URL(t.replace(/[{}]/g, '')).host, 8000), 0);
    } else if (t === 'default' || t === 'on') { settings.tiles = true; settings.tileUrl = null; }
    else setTimeout(() => notice('tiles= ignored: give an http(s) URL with {z}, {x} and {y}, "off" or "default"', 8000), 0);
    saveSettings();
  }
  const drive = {
    joy: null,           // {lin, ang} in -1..1 while the pad is held
    keys: new Set(),     // held key codes
    inhibited: false,    // after an e-stop: nothing moves until every control is let go
    lastWasZero: true,
    lastCmd: { linear: 0, angular: 0 },
  };
  const KEYMAP = { KeyW: 'f', ArrowUp: 'f', KeyS: 'b', ArrowDown: 'b', KeyA: 'l', ArrowLeft: 'l',
                   KeyD: 'r', ArrowRight: 'r' };

  function demand() {
    if (drive.joy) return drive.joy;
    if (drive.keys.size === 0) return null;
    const held = (dir) => [...drive.keys].some((code) => KEYMAP[code] === dir);
    const f = (held('f') ? 1 : 0) - (held('b') ? 1 : 0);
    const t = (held('l') ? 1 : 0) - (held('r') ? 1 : 0);  // left = counter-clockwise = positive
    return { lin: f, ang: t };
  }

  function sendCmd(linear, angular) {
    drive.lastCmd = { linear: linear, angular: angular };
    drive.lastWasZero = linear === 0 && angular === 0;
    send({ type: 'cmd_vel', linear: linear, angular: angular });
    setText('cmd-lin', linear.toFixed(2));
    setText('cmd-ang', (angular * 180 / Math.PI).toFixed(0));
  }

  function tick() {
    const d = demand();
    if (d === null) {
      drive.inhibited = estopLatched();
      if (!drive.lastWasZero) sendCmd(0, 0);
      return;
    }
    if (drive.inhibited || estopLatched()) {
      drive.inhibited = true;
      if (!drive.lastWasZero) sendCmd(0, 0);
      if (!estopLatched() && !estopPending()) notice('e-stop released: let go of the joystick and keys, then drive again');
      return;
    }
    // Round to mm/s and mrad/s: the stream stays short and readable in logs.
    const lin = Math.round(d.lin * settings.maxSpeed * 1000) / 1000;
    const ang = Math.round(d.ang * settings.maxTurn * 1000) / 1000;
    sendCmd(lin + 0, ang + 0);  // + 0 turns -0 into 0
  }
  setInterval(() => { try { tick(); } catch (e) { noteError('tick', e); } }, SEND_PERIOD_MS);

  function stopAll() {
    releaseJoy();
    drive.keys.clear();
    tick();
  }
  window.addEventListener('blur', stopAll);
  document.addEventListener('visibilitychange', () => {
    if (document.hidden) stopAll();
    else if (conn.status === 'lost') reconnectNow();
  });
  window.addEventListener('pagehide', stopAll);

  // Joystick: the pad's centre is zero; up = forward, left = counter-clockwise (positive angular, REP-103).
  const pad = $('joy'), knob = $('knob');
  let joyPointer = null;
  function deadzone(v) {
    const a = Math.abs(v);
    return a < JOY_DEADZONE ? 0 : Math.sign(v) * (a - JOY_DEADZONE) / (1 - JOY_DEADZONE);
  }
  function updateJoy(e) {
    const r = pad.getBoundingClientRect();
    const radius = Math.max(1, r.width / 2 - knob.offsetWidth / 2);
    let dx = (e.clientX - (r.left + r.width / 2)) / radius;
    let dy = (e.clientY - (r.top + r.height / 2)) / radius;
    const m = Math.hypot(dx, dy);
    if (m > 1) { dx /= m; dy /= m; }
    knob.style.transform = 'translate(' + (dx * radius).toFixed(1) + 'px,' + (dy * radius).toFixed(1) + 'px)';
    drive.joy = { lin: deadzone(-dy), ang: deadzone(-dx) };
  }
  function releaseJoy() {
    joyPointer = null;
    drive.joy = null;
    knob.style.transform = '';
    pad.setAttribute('data-active', 'false');
  }
  // Under a latched (or just pressed) e-stop the pad is greyed out and ignores touches: it must not look live.
  function joyDisabled() { return estopLatched() || estopPending(); }
  function updateJoyEnabled() {
    const off = joyDisabled();
    setAttr('joy', 'data-disabled', off ? 'true' : 'false');
    setAttr('joy', 'aria-disabled', off ? 'true' : 'false');
    if (off && joyPointer !== null) releaseJoy();
  }
  pad.addEventListener('pointerdown', (e) => {
    if (joyPointer !== null || (e.pointerType === 'mouse' && e.button !== 0)) return;
    e.preventDefault();
    if (joyDisabled()) { notice('e-stop latched: release it to drive'); return; }
    joyPointer = e.pointerId;
    try { pad.setPointerCapture(e.pointerId); } catch (err) { /* synthetic pointer */ }
    pad.setAttribute('data-active', 'true');
    updateJoy(e);
    tick();
  });
  pad.addEventListener('pointermove', (e) => { if (e.pointerId === joyPointer) updateJoy(e); });
  for (const type of ['pointerup', 'pointercancel', 'lostpointercapture']) {
    pad.addEventListener(type, (e) => { if (e.pointerId === joyPointer) { releaseJoy(); tick(); } });
  }
  pad.addEventListener('contextmenu', (e) => e.preventDefault());  // long-press menu on phones

  function typingIn(target, code) {
    const tag = target && target.tagName;
    if (tag === 'TEXTAREA') return true;
    if (tag === 'INPUT') return target.type !== 'range' || code.startsWith('Arrow');  // arrows move a focused slider
    return false;
  }
  window.addEventListener('keydown', (e) => {
    if (e.ctrlKey || e.metaKey || e.altKey || typingIn(e.target, e.code)) return;
    if (e.code === 'Space' || e.code === 'Escape') {
      e.preventDefault();  // Space would otherwise click a focused button (maybe "RELEASE E-STOP")
      if (!e.repeat) engageEstop();
      return;
    }
    if (!KEYMAP[e.code]) return;
    e.preventDefault();
    if (drive.keys.has(e.code)) return;
    drive.keys.add(e.code);
    tick();
  });
  window.addEventListener('keyup', (e) => {
    if (e.code === 'Space') e.preventDefault();
    if (drive.keys.delete(e.code)) tick();
  });

  // Sliders
  function bindSlider(id, key, show) {
    const input = $(id);
    input.value = String(settings[key]);
    settings[key] = Number(input.value);  // clamped to the slider's range by the browser
    const update = () => {
      settings[key] = Number(input.value);
      setText(id + '-out', show(settings[key]));
      saveSettings();
    };
    input.addEventListener('input', update);
    update();
  }
  bindSlider('max-speed', 'maxSpeed', (v) => v.toFixed(2) + ' m/s');
  bindSlider('max-turn', 'maxTurn', (v) => v.toFixed(1) + ' rad/s (' + (v * 180 / Math.PI).toFixed(0) + '°/s)');

  // ---------------------------------------------------------------- e-stop
  const estopBtn = $('estop');
  const estopPress = { latchedAtDown: null, downAt: 0 };
  let pendingEngageAt = 0;

  function postEstop(engaged) {
    return fetch(new URL('api/estop', location.href), {
      method: 'POST', cache: 'no-store',
      headers: { Authorization: 'Bearer ' + token, 'Content-Type': 'application/json' },
      body: JSON.stringify({ engaged: engaged }),
    }).then((r) => { if (!r.ok) throw new Error('HTTP ' + r.status); });
  }

  function engageEstop() {
    drive.inhibited = true;
    pendingEngageAt = performance.now();
    // Over the socket when it is up (fastest); over HTTP when it is not, so the button works while reconnecting.
    if (!send({ type: 'estop', engaged: true })) {
      postEstop(true).catch(() => notice('E-stop NOT delivered: no connection (the deadman stops the rover)', 8000));
    }
    if (!drive.lastWasZero) sendCmd(0, 0);
    updateEstop();
  }

  function releaseEstop() {
    pendingEngageAt = 0;
    if (!send({ type: 'estop', engaged: false })) {
      postEstop(false).catch(() => notice('release not delivered: no connection'));
    }
  }

  // Engage on pointerdown (no waiting for the finger to lift); release only by a full click on the
  // "RELEASE" face, decided by what the button showed when the press began.
  estopBtn.addEventListener('pointerdown', (e) => {
    estopPress.latchedAtDown = estopLatched();
    estopPress.downAt = performance.now();
    if (!estopPress.latchedAtDown) engageEstop();
  });
  estopBtn.addEventListener('click', () => {
    const recentPress = performance.now() - estopPress.downAt < 5000 && estopPress.latchedAtDown !== null;
    const wasLatched = recentPress ? estopPress.latchedAtDown : estopLatched();
    estopPress.latchedAtDown = null;
    if (wasLatched) releaseEstop();
    else if (!recentPress) engageEstop();  // keyboard click (Enter); a pointer press already engaged on pointerdown
  });

  // engaged by this page and not yet confirmed by a state document
  function estopPending() { return pendingEngageAt > 0 && performance.now() - pendingEngageAt < 3000; }

  function updateEstop() {
    const latched = estopLatched();
    if (latched) pendingEngageAt = 0;
    const pending = estopPending();
    estopBtn.textContent = latched ? 'RELEASE E-STOP' : (pending ? 'E-STOP…' : 'E-STOP');
    estopBtn.setAttribute('data-latched', latched ? 'true' : 'false');
    estopBtn.setAttribute('data-pending', pending ? 'true' : 'false');
    updateJoyEnabled();
  }

  // ---------------------------------------------------------------- the map (map.js)
  const css = getComputedStyle(document.documentElement);
  const color = (name, fallback) => (css.getPropertyValue(name) || '').trim() || fallback;
  const map = window.RoverMap.create($('map'), {
    colors: { odom: color('--odom', '#1f6feb'), map: color('--map', '#d9730d'), truth: color('--truth', '#2da44e'),
              scan: color('--scan', '#cf222e'), gps: color('--gps', '#8250df') },
    onAuto: (on) => $('fit').setAttribute('aria-pressed', on ? 'true' : 'false'),
    tileUrl: settings.tileUrl || $('map').getAttribute('data-tile-url'),
    tilesOn: settings.tiles,
    // the attribution shows whenever a tile is on the screen
    onTiles: (status) => { $('map-attrib').hidden = status !== 'shown'; setAttr('map', 'data-tiles', status); },
  });
  $('fit').addEventListener('click', () => map.fit());
  const tilesBtn = $('tiles');
  tilesBtn.setAttribute('aria-pressed', settings.tiles ? 'true' : 'false');
  tilesBtn.addEventListener('click', () => {
    settings.tiles = !settings.tiles;
    saveSettings();
    map.setTiles(settings.tiles);
    tilesBtn.setAttribute('aria-pressed', settings.tiles ? 'true' : 'false');
  });
  $('clear-paths').addEventListener('click', () => map.clear());

  // ---------------------------------------------------------------- readouts
  // A link is only as "connected" as the newest word about it: when the daemon goes quiet (or the page lost it)
  // or a connected link's counters stop moving, the row says stale instead.
  const linkSeen = { arduino: { sum: null, at: 0 }, phone: { sum: null, at: 0 } };
  function noteLinkCounters(s) {
    const now = performance.now();
    for (const name of Object.keys(linkSeen)) {
      const l = obj(pick(s, 'links', name));
      const sum = l ? LINK_COUNTERS[name].reduce((acc, k) => acc + (num(l[k]) || 0), 0) : null;
      const seen = linkSeen[name];
      if (sum !== seen.sum || l === null || l.connected !== true) { seen.sum = sum; seen.at = now; }
    }
  }
  // {state: 'up'|'down'|'stale'|'unknown'|'off', text}
  function linkStatus(name, l) {
    const now = performance.now();
    const docAge = conn.lastStateAt ? now - conn.lastStateAt : Infinity;
    if (conn.status !== 'live' || docAge > DOC_STALE_MS) {
      return { state: 'unknown', text: conn.lastStateAt
        ? 'unknown · no news from the daemon for ' + (docAge / 1000).toFixed(0) + ' s' : 'unknown' };
    }
    if (!obj(l)) return { state: 'unknown', text: '—' };
    if (l.connected === false) return { state: l.configured === false ? 'off' : 'down',
                                        text: l.configured === false ? 'not configured' : 'DOWN' };
    if (l.connected !== true) return { state: 'unknown', text: '?' };
    const quiet = now - linkSeen[name].at;
    if (quiet > LINK_STALE_MS[name]) return { state: 'stale', text: 'STALE · no data for ' + (quiet / 1000).toFixed(0) + ' s' };
    return { state: 'up', text: 'connected' };
  }
  function linkText(st, l, keys) {
    const parts = [st.text];
    if (obj(l)) for (const [k, label] of keys) { const v = num(l[k]); if (v !== null) parts.push(label + ' ' + v); }
    return parts.join(' · ');
  }
  function setDot(id, state) { setAttr(id, 'data-state', state); }

  function updateReadouts() {
    const s = lastState;
    const fresh = conn.status === 'live' && conn.lastStateAt && performance.now() - conn.lastStateAt <= DOC_STALE_MS;
    const mode = pick(s, 'mode');
    setText('mode-v', typeof mode === 'string' ? mode : '—');
    setAttr('mode', 'data-mode', typeof mode === 'string' ? mode : '');
    setAttr('mode', 'data-fresh', fresh ? 'true' : 'false');
    setText('r-speed', fmt(pick(s, 'odom', 'vx'), 2, 'm/s'));
    const vx = num(pick(s, 'odom', 'vx'));
    setText('h-speed', fresh && vx !== null ? vx.toFixed(2) + ' m/s' : '— m/s');
    const vyaw = num(pick(s, 'odom', 'vyaw'));
    setText('r-turn', vyaw === null ? '—' : vyaw.toFixed(2) + ' rad/s (' + deg(vyaw).toFixed(0) + '°/s)');
    // a stale estimate is held, not measured: say so, and which sensors are silent
    const staleText = (p) => p.stale !== true ? ''
      : ' · STALE' + (Array.isArray(p.silent) && p.silent.length ? ' (silent: ' + p.silent.join(', ') + ')' : '');
    const poseText = (p) => !obj(p) || num(p.x) === null ? '—'
      : fmt(p.x, 2) + ', ' + fmt(p.y, 2) + ' m · ' + fmt(headingDeg(p.yaw), 0, '°') + staleText(p);
    setText('r-odom', poseText(pick(s, 'odom')));
    setText('r-map', poseText(pick(s, 'map')));
    const sonarRange = num(pick(s, 'sonar', 'range_m'));
    const sonarAngle = num(pick(s, 'sonar', 'angle_deg'));
    setText('r-sonar', (sonarRange === null ? 'no echo' : sonarRange.toFixed(2) + ' m') +
      (sonarAngle === null ? '' : ' @ ' + sonarAngle.toFixed(0) + '°'));
    const gps = obj(pick(s, 'gps'));
    setText('r-gps', gps && num(gps.lat) !== null
      ? num(gps.lat).toFixed(6) + ', ' + fmt(gps.lon, 6) + ' ± ' + fmt(gps.accuracy_m, 1, 'm')
      : 'no fix');
    // a sensor the filter keeps refusing is the warning itself; otherwise what each sensor got fused
    const fusion = obj(pick(s, 'fusion'));
    const warnings = fusion && Array.isArray(fusion.warnings) ? fusion.warnings.filter((w) => typeof w === 'string') : [];
    const counts = Object.entries((fusion && obj(fusion.sensors)) || {})
      .map(([n, c]) => n + ' ' + fmt(pick(c, 'fused'), 0) + '/' + fmt(pick(c, 'rejected'), 0));
    setText('r-fusion', warnings.length ? '⚠ ' + warnings.join(' · ')
      : counts.length ? counts.join(' · ') + ' fused/rejected' : '—');
    setAttr('r-fusion', 'data-warn', warnings.length ? 'true' : 'false');
    for (const [side, key] of [['l', 'left'], ['r', 'right']]) {
      const w = pick(s, 'wheels', key);
      setText('w-' + side + '-target', fmt(pick(w, 'target_mps'), 2));
      setText('w-' + side + '-measured', fmt(pick(w, 'measured_mps'), 2));
      setText('w-' + side + '-command', fmt(pick(w, 'command'), 2));
    }
    const ard = pick(s, 'links', 'arduino'), phone = pick(s, 'links', 'phone');
    const ardSt = linkStatus('arduino', ard), phoneSt = linkStatus('phone', phone);
    setText('l-arduino', linkText(ardSt, ard, [['frames', 'frames'], ['crc_errors', 'CRC errors']]));
    const phoneProblem = pick(phone, 'problem');  // what the phone app refused or lacks, one line
    setText('l-phone', linkText(phoneSt, phone, [['imu_samples', 'IMU'], ['gps_fixes', 'fixes'], ['rejected', 'rejected']]) +
      (typeof phoneProblem === 'string' ? ' · ' + phoneProblem : ''));
    for (const [id, st] of [['arduino', ardSt], ['phone', phoneSt]]) {
      setDot('l-' + id + '-dot', st.state);
      setDot('h-' + id + '-dot', st.state);
    }
    setAttr('h-links', 'title', 'Arduino: ' + ardSt.text + ' · phone: ' + phoneSt.text);
    updateBattery(obj(pick(s, 'host')), fresh);
    updateFlags(s, fresh);
    const times = conn.msgTimes;
    const rate = times.length > 1 ? (times.length - 1) * 1000 / (times[times.length - 1] - times[0]) : null;
    const age = conn.lastMsgAt ? (performance.now() - conn.lastMsgAt) / 1000 : null;
    setText('r-rate', rate === null ? '—' : rate.toFixed(0) + ' Hz · age ' + age.toFixed(1) + ' s · t ' + fmt(pick(s, 't'), 1, 's'));
    $('legend-truth').hidden = !map.hasTruth();
    updateEstop();
  }

  // The battery of the computer running roverd (the laptop riding the rover): in the header only when it has
  // one; red when the daemon says it is low (host.battery_warn_pct, off the charger): bring the rover back.
  function updateBattery(host, fresh) {
    const pct = host ? num(host.battery_pct) : null;
    const charging = host && host.charging === true;
    const low = pct !== null && host.low === true;
    const shown = pct === null ? '—' : pct.toFixed(0) + '%' + (charging ? '+' : '');
    $('h-batt').hidden = pct === null || !fresh;
    setText('h-batt-v', shown);
    setAttr('h-batt', 'data-level', low ? 'low' : '');
    setText('r-battery', pct === null ? (host && host.on_mains === true ? 'on mains, no battery' : 'no battery reading')
      : shown + (charging ? ' (charging)' : host.on_mains === true ? ' (on the charger)' : '') + (low ? ' · LOW' : ''));
    setAttr('r-battery', 'data-level', low ? 'low' : '');
  }

  // The safety flags in words a driver reads right: an expired deadman is the normal idle state (nobody is
  // driving); it is a warning only while a control is held, when it means the commands are not arriving.
  function updateFlags(s, fresh) {
    const safety = obj(pick(s, 'safety'));
    const flag = (id, on, text, level) => {
      setAttr(id, 'data-on', on ? 'true' : 'false');
      setAttr(id, 'data-level', level);
      setText(id, text);
    };
    if (!safety || !fresh) {
      flag('s-estop', false, 'e-stop ?', '');
      flag('s-deadman', false, 'commands ?', '');
      flag('s-obstacle', false, 'obstacle ?', '');
      return;
    }
    const estop = safety.estop === true;
    flag('s-estop', estop, estop ? 'E-STOP latched' : 'e-stop off', estop ? 'alarm' : 'ok');
    const expired = safety.deadman_expired === true;
    const driving = demand() !== null && !drive.inhibited && !estop;
    if (!expired) flag('s-deadman', false, 'driving', 'ok');
    else if (driving) flag('s-deadman', true, 'commands not arriving (deadman)', 'warn');
    else flag('s-deadman', true, estop ? 'stopped' : 'idle · waiting for the joystick', 'idle');
    const hold = safety.obstacle_hold === true;
    flag('s-obstacle', hold, hold ? 'obstacle hold' : 'path clear', hold ? 'warn' : 'ok');
  }

  let lastReadoutsAt = 0;
  function frame(now) {
    try {
      map.renderIfDirty();
    } catch (e) { noteError('render', e); }
    try {
      if (now - lastReadoutsAt > 100) { lastReadoutsAt = now; updateReadouts(); }
    } catch (e) { noteError('readouts', e); }
    requestAnimationFrame(frame);
  }
  requestAnimationFrame(frame);

  // ---------------------------------------------------------------- recording toggle
  // The recorder lives in the daemon (POST /api/record); the button shows its state, polled every 2 s.
  const recordBtn = $('record');
  let recording = false;
  function showRecording(st) {
    recording = !!(st && st.recording);
    recordBtn.setAttribute('data-recording', recording ? 'true' : 'false');
    recordBtn.textContent = recording ? '■ Stop rec' : '● Rec';
    recordBtn.title = recording && st.path ? 'Recording to ' + st.path : 'Record every topic to an MCAP file on the rover';
    recordBtn.hidden = !!(st && st.available === false);
    // on the map, readable on a phone (no hover there): the file's name, its size, or the recorder's error
    const path = recording && typeof st.path === 'string' ? st.path : '';
    const size = num(st && st.bytes);
    const err = st && typeof st.error === 'string' && st.error ? st.error : '';
    $('rec-status').hidden = !recording && !err;
    setAttr('rec-status', 'data-error', err ? 'true' : 'false');
    setAttr('rec-status', 'title', path);
    setText('rec-file', err ? 'error: ' + err
      : (path.split('/').pop() || 'recording') + (size !== null ? ' · ' + (size / 1e6).toFixed(1) + ' MB' : ''));
  }
  function recordRequest(method, body) {
    if (!token) return Promise.resolve(null);
    return fetch(new URL('api/record', location.href), {
      method: method, cache: 'no-store',
      headers: Object.assign({ Authorization: 'Bearer ' + token }, body ? { 'Content-Type': 'application/json' } : {}),
      body: body ? JSON.stringify(body) : undefined,
    }).then((r) => (r.ok ? r.json() : null)).catch(() => null);
  }
  function pollRecording() { recordRequest('GET').then((st) => { if (st) showRecording(st); }); }
  recordBtn.addEventListener('click', () => {
    recordRequest('POST', { recording: !recording }).then((st) => {
      if (st) showRecording(st); else notice('recording could not be toggled');
    });
  });
  setInterval(pollRecording, 2000);
  pollRecording();

  // ---------------------------------------------------------------- hooks for tests and the console
  window.roverdPage = Object.freeze({
    state: () => lastState,
    connection: () => conn.status,
    sent: () => sentLog.slice(),
    errors: () => ({ count: errors.count, last: errors.last }),
    settings: () => Object.assign({}, settings),
    onState: (fn) => { stateListeners.add(fn); return () => stateListeners.delete(fn); },
    reconnect: reconnectNow,
  });

  connect();
})();
