// vlink's operator console. It speaks only the server's public API (docs/API.md): the server
// owns the workflow and refuses what is not allowed; this page shows the state, asks for the
// technician's decisions and never decides for the server.

import { api, ApiError, Socket } from './net.js';
import { CameraView } from './camera.js';
import { jointsChart, recoveryChart, rpyChart } from './charts.js';

const $ = (sel) => document.querySelector(sel);
const PHASES = [
  ['normal', 'Normal'],
  ['fault_suspected', 'Fault suspected'],
  ['joint_confirmed', 'Joint confirmed'],
  ['calibrated', 'Calibration valid'],
  ['angle_recovered', 'Angle recovered'],
  ['angle_accepted', 'Angle accepted'],
  ['plan_previewed', 'Plan previewed'],
  ['approved', 'Approved'],
  ['executing', 'Executing'],
  ['verified', 'Verified'],
];
const HOLD_MS = 1500;
const PHASE_WORDS = Object.fromEntries([...PHASES, ['aborted', 'Aborted']]);
/** A server's reason as a sentence: a capital first, a full stop last. */
const sentence = (t) => (t ? `${t[0].toUpperCase()}${t.slice(1).replace(/[.\s]*$/, '.')}` : '');

// What the page knows; the server's word is `state` (the /ws/state document).
const S = {
  me: null,
  state: null,
  // The newest /ws/state document not yet shown (shown at the next animation frame).
  pendingState: null,
  shownKey: null,
  plan: null,
  planId: null,
  scenarios: null,
  task: null,
  links: { state: false, camera: false },
  sockets: [],
};
// For tests and for curious operators: counters of what arrived.
window.vlink = { S, stats: { stateMessages: 0, errors: [] } };

let scene = null;
let camera = null;

// ---------- small DOM helpers ----------
function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === 'class') e.className = v;
    else if (k === 'on') for (const [ev, f] of Object.entries(v)) e.addEventListener(ev, f);
    else if (k === 'dataset') Object.assign(e.dataset, v);
    else if (v !== undefined && v !== null && v !== false) e.setAttribute(k, v === true ? '' : v);
  }
  for (const c of children.flat()) if (c !== null && c !== undefined && c !== false) e.append(c);
  return e;
}
const fmt = (x, d = 2) => (x === null || x === undefined || Number.isNaN(x) ? '-' : Number(x).toFixed(d));
const isTech = () => S.me?.role === 'technician';
const isTrainer = () => S.me?.role === 'trainer';

let toastTimer = null;
/**
 * A short message over the header's left part (the name, the phase, the link): never over a
 * button, never over the panel. Refusals of a button's call are said beside that button instead
 * (`refuse`), where the technician is looking.
 */
function toast(message, kind = 'error') {
  let t = $('#toast');
  if (!t) {
    t = el('div', { id: 'toast', role: 'alert' });
    document.body.append(t);
  }
  t.className = `toast ${kind}`;
  t.textContent = message;
  t.hidden = false;
  placeToast(t);
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => (t.hidden = true), kind === 'error' ? 8000 : 3500);
}

/** A toast on screen is laid out again (the header under it changed its words or its size). */
function replaceToast() {
  const t = $('#toast');
  if (t && !t.hidden) placeToast(t);
}

// Whatever changes the header's size (the phase's words, the user's name, a rotated tablet), a
// toast over it is laid out again.
new ResizeObserver(replaceToast).observe($('.bar'));

/** Lays the toast over the header, from its left edge, short of every button in it. */
function placeToast(t) {
  const bar = $('#console:not([hidden]) .bar');
  const r = bar?.getBoundingClientRect();
  const estop = $('#estop').getBoundingClientRect();
  const set = (left, top, width, height) => {
    t.style.setProperty('left', `${left}px`);
    t.style.setProperty('top', `${top}px`);
    t.style.setProperty('width', `${Math.max(120, width)}px`);
    t.style.setProperty('height', `${Math.max(32, height)}px`);
  };
  if (!r || r.height === 0 || r.bottom < 40) return set(8, 8, estop.left - 20, 56);
  const box = { left: r.left + 4, top: Math.max(0, r.top) + 4, right: estop.left - 8, bottom: r.bottom - 4 };
  // Each button in the way cuts the box: from the right when there is room on its left, else
  // from below (on a phone the header wraps and "Log out" sits on a row of its own).
  for (const b of [...bar.querySelectorAll('button')].map((x) => x.getBoundingClientRect()).filter((x) => x.width > 0)) {
    const hits = b.left < box.right && box.left < b.right && b.top < box.bottom && box.top < b.bottom;
    if (!hits) continue;
    if (b.left - 8 - box.left >= 160) box.right = b.left - 8;
    else box.bottom = Math.min(box.bottom, b.top - 4);
  }
  return set(box.left, box.top, box.right - box.left, box.bottom - box.top);
}

/** Says a refusal beside the button whose call it was (replacing an earlier one there). */
function refuse(button, message) {
  if (!button?.isConnected) return toast(message);
  const host = button.closest('.buttons, .plan-form, .offer, form, .scenario');
  const next = button.nextElementSibling;
  let p = host ? host.querySelector(':scope > .refusal') : next?.classList.contains('refusal') ? next : null;
  if (!p) {
    p = el('p', { class: 'refusal', role: 'alert' });
    if (host) host.append(p);
    else button.after(p);
  }
  p.textContent = message;
  return undefined;
}

/** Runs an API call from a button: disables it meanwhile, says the server's refusal in words. */
async function act(button, f, success) {
  if (button) button.disabled = true;
  try {
    const r = await f();
    if (success) toast(success, 'ok');
    return r;
  } catch (e) {
    if (e instanceof ApiError && e.status === 401) return showLogin('Your session ended: log in again.');
    const message = e instanceof ApiError ? `${e.message}` : String(e);
    // A refusal is a next step, not a fault of the page: logged as information.
    console.info(`vlink: refused: ${message}`);
    refuse(button, `Refused: ${message.replace(/[.\s]*$/, '.')}${nextStepFor(message)}`);
    return undefined;
  } finally {
    if (button) button.disabled = false;
  }
}

/** What to do after a refusal the page knows how to answer. */
function nextStepFor(message) {
  if (!/tag (was detected )?in \d+ frames|does not see the tag/i.test(message)) return '';
  // Said once on a card: where the card already gives the way back, the refusal points to it.
  if (document.querySelector('#tag-way-back')) return ' Bring the tag back into the camera\'s view first (above).';
  return ` ${tagWayBack()}`;
}

/** How to bring the tag back into the camera's view (the real cell's look motion is issue 12). */
function tagWayBack() {
  return 'The camera must see the tag before the angle can be measured: in the simulated cell, ask a trainer to uncover the camera, or to reset the arm to home and stage the fault again (Trainer tab); on a real cell, bring the tool back into the camera\'s view with the arm\'s own pendant, then recover the angle again.';
}

/** A number from a field, or an Error naming the field when it is empty or not a number. */
function numberFrom(input, name) {
  const text = String(input.value).trim();
  const v = Number(text);
  if (text === '' || !Number.isFinite(v)) throw new Error(`${name} is ${text === '' ? 'empty' : `not a number ("${text}")`}: enter a number`);
  return v;
}

// ---------- login ----------
function showLogin(message = '') {
  for (const s of S.sockets) s.close();
  S.sockets = [];
  S.me = null;
  S.lastStateAt = null;
  $('#console').hidden = true;
  $('#login').hidden = false;
  $('#login-error').textContent = message;
  $('#login-user').focus();
}

async function startConsole(me) {
  S.me = me;
  document.body.dataset.role = me.role;
  $('#login').hidden = true;
  $('#console').hidden = false;
  $('#who').textContent = `${me.user} · ${me.role}`;
  // Streams first: the camera's first frame should not wait for anything else.
  camera = new CameraView($('#camera'), $('#cam-fps'), { onLink: (up) => link('camera', up) });
  S.sockets.push(camera.socket);
  S.sockets.push(new Socket('/ws/state', { onLink: (up) => link('state', up), onMessage: onStateMessage }));
  window.vlink.camera = camera;
  try {
    // The 3D view (three.js, the largest module) loads after the streams have started.
    if (!scene) {
      const { ArmScene } = await import('./scene.js');
      scene ||= new ArmScene($('#scene'));
    }
    window.vlink.scene = scene;
    if (S.me !== me) return; // logged out while it loaded
    const [urdf, scen] = await Promise.all([
      fetch('/api/robot.urdf', { credentials: 'same-origin' }).then((r) => {
        if (!r.ok) throw new ApiError(r.status, 'urdf', 'the arm description did not load');
        return r.text();
      }),
      api('GET', '/api/scenarios'),
    ]);
    if (!scene.robot) scene.load(urdf);
    S.scenarios = scen;
    scene.setPoints(scen.points_m);
    // A plan that arrived before the view had loaded is drawn now (a reload, a second tablet).
    if (S.plan) showPlan(S.plan);
    scene.frame();
    renderScenarios();
    if (S.state) onState(S.state, true);
  } catch (e) {
    if (S.me === me) toast(`Could not load the arm: ${e.message}`);
  }
}

$('#login-form').addEventListener('submit', async (ev) => {
  ev.preventDefault();
  const user = $('#login-user').value.trim();
  const password = $('#login-password').value;
  try {
    const r = await api('POST', '/api/session', { user, password });
    $('#login-password').value = '';
    await startConsole({ user: r.user, role: r.role });
  } catch (e) {
    $('#login-error').textContent = e.message;
  }
});

$('#logout').addEventListener('click', async () => {
  await api('DELETE', '/api/session').catch(() => {});
  showLogin('Logged out.');
});

// ---------- e-stop: every role, every state, one tap ----------
$('#estop').addEventListener('click', async () => {
  if (!S.me) {
    // The server takes stops from logged-in users only (nobody on the network can stop a line).
    $('#login-error').textContent = 'E-STOP NOT SENT: log in first to stop the arm from here. To stop it now, use the cell\'s hardware stop.';
    return;
  }
  try {
    await api('POST', '/api/estop');
    toast('E-stop: the arm is stopped and holds.', 'ok');
  } catch (e) {
    toast(`E-STOP NOT CONFIRMED by the server: ${e.message}. Use the cell's hardware stop.`);
  }
});

// ---------- the link ----------
function link(which, up) {
  S.links[which] = up;
  showLink();
  if (!(S.links.state && S.links.camera) && S.me) checkSession();
}

/** State messages come 25 times a second: this long without one, the server is silent. */
const SILENT_MS = 2000;

function showLink() {
  const all = S.links.state && S.links.camera;
  // A server that hangs keeps its sockets open and sends nothing: silence is a lost link too.
  const silentMs = S.lastStateAt ? performance.now() - S.lastStateAt : 0;
  const silent = all && S.me && silentMs > SILENT_MS;
  const l = $('#link');
  const up = String(all && !silent);
  if (l.dataset.up !== up) l.dataset.up = up;
  const words = !all ? 'reconnecting' : silent ? 'no word' : 'live';
  if (l.textContent !== words) {
    l.textContent = words;
    replaceToast();
  }
  const b = $('#banner');
  let text = '';
  if (!all && S.me) {
    text = `Link to the server lost (${[!S.links.state && 'state', !S.links.camera && 'camera']
      .filter(Boolean)
      .join(', ')}): reconnecting by itself. What you see may be old.`;
  } else if (silent) {
    text = `No word from the server for ${(silentMs / 1000).toFixed(0)} s: what you see may be old. If the arm must stop, use E-STOP or the cell's hardware stop.`;
  }
  if (b.textContent !== text) b.textContent = text;
  if (b.hidden !== !text) b.hidden = !text;
}
setInterval(showLink, 500);

let checking = false;
async function checkSession() {
  if (checking) return;
  checking = true;
  try {
    const me = await api('GET', '/api/session');
    if (!me.user) showLogin('Your session ended: log in again.');
  } catch {
    // The server is away: the sockets keep retrying.
  } finally {
    checking = false;
  }
}

// ---------- state ----------
function onStateMessage(data) {
  let doc;
  try {
    doc = JSON.parse(data);
  } catch {
    return;
  }
  window.vlink.stats.stateMessages += 1;
  const wasSilent = S.lastStateAt && performance.now() - S.lastStateAt > SILENT_MS;
  S.lastStateAt = performance.now();
  if (wasSilent) showLink();
  // The server sends each joint state as it comes (up to 100 a second): the page shows the
  // newest once a frame.
  const scheduled = S.pendingState !== null;
  S.pendingState = doc;
  if (!scheduled) {
    requestAnimationFrame(() => {
      const newest = S.pendingState;
      S.pendingState = null;
      onState(newest, false);
    });
  }
}

/** The joints as the pipeline believes them (the server's rule: the readings, the broken joint at its recovered angle). */
const believedJoints = (doc) => doc.believed_deg || doc.joints.q_measured_deg;

/**
 * A server that restarted keeps its calibrations, plans and audit but not the fault, the angle or
 * the current plan: say so, with what this page was showing, rather than quietly show "Normal".
 */
function noticeRestart(prev, doc) {
  const was = prev?.workflow;
  const lost = [];
  if (was?.confirmed_joint || was?.suspected_joint) lost.push(`the fault on joint ${was.confirmed_joint || was.suspected_joint}`);
  if (was?.recovery) lost.push(`the recovered angle (${fmt(was.recovery.angle_deg, 2)}°)`);
  if (was?.current_plan) lost.push(was.current_plan);
  const at = new Date(doc.server.started_unix * 1000).toLocaleTimeString();
  const b = $('#restart-notice');
  b.replaceChildren(
    el('span', {}, `The server restarted at ${at}. ${lost.length ? `What this page showed before is gone: ${lost.join(', ')}. ` : ''}`
      + 'The cell shows what the server knows now; the audit keeps what was done. A fault still present is detected again.'),
    button('Understood', { id: 'restart-ok' }, () => (b.hidden = true)));
  b.hidden = false;
}

let auditRecords = null;
function onState(doc, force) {
  const prev = S.state;
  S.state = doc;
  const wf = doc.workflow || {};
  const started = doc.server?.started_unix;
  if (started !== undefined) {
    if (S.serverStarted !== undefined && S.serverStarted !== started) {
      noticeRestart(prev, doc);
      S.plan = null;
      S.planId = undefined;
    }
    S.serverStarted = started;
  }
  // The audit is reloaded when the database moved (pushed on this socket, never polled).
  if (doc.server && doc.server.records !== auditRecords) {
    auditRecords = doc.server.records;
    if (!$('.tab[data-tab="audit"]').hidden) loadAudit();
  }
  const phaseEl = $('#phase');
  // A plan that failed validation has a state of its own on screen: refused, not "previewed".
  const refused = planRefused(wf);
  const shownPhase = refused ? 'plan_refused' : wf.phase || '';
  const linkDown = doc.link && doc.link.connected === false;
  const phaseText = (refused ? 'Plan refused' : PHASE_WORDS[wf.phase] || wf.phase || '-') + (doc.joints.estopped ? ' · E-STOPPED' : '') + (linkDown ? ' · ARM DISCONNECTED' : '');
  // 25 messages a second: touch the DOM only when something changed.
  if (phaseEl.textContent !== phaseText || phaseEl.dataset.phase !== shownPhase) {
    phaseEl.dataset.phase = shownPhase;
    phaseEl.textContent = phaseText;
    // The header may re-flow (a phone's wraps): a toast over it is laid out again at once.
    replaceToast();
  }
  if (scene?.robot) {
    scene.setArm(believedJoints(doc));
    scene.markJoint(wf.confirmed_joint || wf.suspected_joint || null);
  }
  renderJoints(doc);
  renderProgress(doc);
  renderTagWatch(doc);
  const lens = $('#sim-lens');
  const covered = String(!!doc.camera?.lens_covered);
  if (lens.getAttribute('aria-pressed') !== covered) {
    lens.setAttribute('aria-pressed', covered);
    lens.textContent = covered === 'true' ? 'Uncover the camera' : 'Cover the camera';
  }
  // What a card shows: it is rebuilt when any of these changes (a calibration stored, say).
  const key = `${wf.phase}|${wf.epoch}|${wf.current_plan}|${S.me?.role}|${doc.joints.estopped}|${doc.link?.connected}|${doc.link?.epoch}|${wf.calibration?.method ?? ''}|${wf.calibration?.rms_px ?? ''}`;
  if (force || key !== S.shownKey) {
    S.shownKey = key;
    renderSteps(wf);
    renderAction(doc);
    if (wf.current_plan !== S.planId) loadPlan(wf.current_plan);
    showPreview(wf);
  }
}

/** Frames without the tag before the page warns (the camera runs at about 30 per second). */
const TAG_LOST_FRAMES = 15;
/** A camera whose last frame is older than this has stopped, s (the server's own limit). */
const CAMERA_STALLED_SECS = 1;

/**
 * While a plan runs, and on the cards that need the camera, a warning as soon as the camera has
 * lost the tag: the verification needs it, and the angle cannot be measured without it.
 */
function renderTagWatch(doc) {
  const w = $('#tag-watch');
  if (!w) return;
  const lost = doc.camera?.frames_without_tag ?? 0;
  const phase = doc.workflow?.phase;
  // A camera that has given no frame (a real one not connected), or none for a while (unplugged,
  // a topic gone quiet), is said so, not taken for one that sees the tag.
  const none = doc.camera?.frames === 0;
  const age = doc.camera?.frame_age_secs;
  const stalled = !none && typeof age === 'number' && age > CAMERA_STALLED_SECS;
  // The healthy arm's card says only a camera that stopped: a tag out of view there is the arm's
  // usual work (a calibration run asked from there is refused with the way to bring it back).
  const show = none || stalled || (lost >= TAG_LOST_FRAMES && phase !== 'normal');
  const text = !show ? '' : none
    ? 'The camera has given no frame yet: check that it is connected and running.'
    : stalled
    ? `The camera has given no frame for ${age.toFixed(1)} s: check that it is connected and running.${phase === 'executing' ? ' The run can only be verified if it sees the tag again.' : ''}`
    : phase === 'executing'
    ? `The camera has lost the tag (${lost} frames): the run can only be verified if the camera sees it again. If the tool is leaving the camera's view, E-STOP.`
    : `The camera does not see the tag now (${lost} frames).${document.querySelector('#tag-way-back') ? '' : ` ${tagWayBack()}`}`;
  if (w.textContent !== text) w.textContent = text;
  w.hidden = !show;
}

function planRefused(wf) {
  return wf.phase === 'plan_previewed' && S.plan && S.planId === wf.current_plan && S.plan.ok === false;
}

function renderSteps(wf) {
  const idx = PHASES.findIndex(([p]) => p === wf.phase);
  const refused = planRefused(wf);
  $('#steps').replaceChildren(
    ...PHASES.map(([p, name], i) => (refused && p === 'plan_previewed'
      ? el('li', { class: 'now refused' }, 'Plan refused')
      : el('li', { class: i < idx ? 'done' : i === idx ? 'now' : '' }, name))),
    ...(wf.phase === 'aborted' ? [el('li', { class: 'now aborted' }, 'Aborted')] : []),
  );
}

let jointRowsBuilt = false;
function renderJoints(doc) {
  // The table is only read when its tab is open.
  if (jointRowsBuilt && $('.tab[data-tab="joints"]').hidden) return;
  const tbody = $('#joint-rows');
  const wf = doc.workflow || {};
  const j = doc.joints;
  if (!jointRowsBuilt) {
    tbody.replaceChildren(
      ...j.q_cmd_deg.map((_, i) =>
        el('tr', { dataset: { joint: String(i + 1) } },
          el('td', {}, `${i + 1}`), el('td', { class: 'mono' }), el('td', { class: 'mono' }), el('td', { class: 'mono' }), el('td')),
      ),
    );
    jointRowsBuilt = true;
  }
  // The gripper, as the arm reports it (none: the arm reports no fingers).
  const f = j.fingers_closed_pct;
  $('#fingers').textContent = Number.isFinite(f)
    ? `Fingers: ${f < 1 ? 'open' : f > 99 ? 'closed' : 'moving'} (${fmt(f, 0)} % closed)`
    : 'Fingers: not reported by this arm';
  [...tbody.children].forEach((tr, i) => {
    const c = tr.children;
    const diff = j.q_cmd_deg[i] - j.q_measured_deg[i];
    c[1].textContent = `${fmt(j.q_cmd_deg[i], 2)}°`;
    c[2].textContent = `${fmt(j.q_measured_deg[i], 2)}°`;
    c[3].textContent = `${fmt(diff, 2)}°`;
    const suspected = wf.suspected_joint === i + 1;
    const confirmed = wf.confirmed_joint === i + 1;
    tr.className = confirmed ? 'confirmed' : suspected ? 'suspected' : '';
    // The suspected joint can be confirmed from here too (technicians, while a fault is suspected).
    const canConfirm = wf.phase === 'fault_suspected' && isTech();
    // A broken joint's encoder reading is not its angle: beside it, the angle the camera
    // recovered, and whether the technician accepted it (what plans are made with).
    const r = wf.recovery;
    const angle = confirmed && r && r.joint === i + 1
      ? ` · camera: ${fmt(r.angle_deg, 2)}° ${r.accepted ? '(accepted, used for plans)' : '(recovered, not accepted)'}`
      : confirmed ? ' · angle not recovered yet' : '';
    const label = confirmed ? `confirmed broken (encoder dead)${angle}` : suspected && !canConfirm ? 'suspected' : '';
    const want = canConfirm ? `confirm-${i + 1}` : label;
    if (c[4].dataset.shown !== want) {
      c[4].dataset.shown = want;
      c[4].replaceChildren(canConfirm
        ? button(suspected ? `Confirm joint ${i + 1} (suspected)` : `Confirm ${i + 1}`, { class: suspected ? 'primary' : '', dataset: { confirm: String(i + 1) } },
          (e) => act(e.target, () => api('POST', '/api/fault/confirm', { joint: i + 1 })))
        : label);
    }
  });
}

// ---------- the workflow card ----------
function button(label, attrs, onClick) {
  return el('button', { type: 'button', ...attrs, on: { click: onClick } }, label);
}

function techOnly(node) {
  return isTech() ? node : el('p', { class: 'muted' }, 'A technician acts here; you are watching.');
}

/** The arm's driver is lost (the server's word in the state document). */
const armLinkDown = () => S.state?.link?.connected === false;

/**
 * A control on the way to moving the arm (a plan, its approval, its execution, the calibration
 * run): left out while the arm's driver is lost, when the server refuses each of them; the card's
 * #link-lost says why, and they are drawn again when the driver is back.
 */
function whileLinked(node) {
  return armLinkDown() ? null : node;
}

/**
 * The calibration run's button, wherever a card offers it (one id, one call): it takes a fresh
 * press of its own, as Execute does, so a finger that went down on something else cannot plan it;
 * none while the arm's driver is lost (as `whileLinked`).
 */
function calibrationRunButton(label, attrs = {}) {
  if (armLinkDown()) return null;
  return freshPress(button(label, { ...attrs, id: 'do-calibration-run' }),
    (b) => act(b, () => api('POST', '/api/calibration/run'), 'Calibration run planned: check the motion, then hold to approve it.'));
}

/** The look motion: the healthy joints visit a few nearby configurations so that the camera sees the tag from several views; planned, previewed and approved like any plan. */
function lookButton(label, attrs = {}) {
  if (armLinkDown()) return null;
  return freshPress(button(label, { ...attrs, id: 'do-look' }),
    (b) => act(b, () => api('POST', '/api/recovery/look'), 'Look motion planned: check it in the 3D view, then hold to approve it.'));
}

function renderAction(doc) {
  const wf = doc.workflow || {};
  const box = $('#action');
  const parts = [];
  const cal = wf.calibration;
  const calText = cal ? `hand-eye calibration ${cal.method}${Number.isFinite(cal.rms_px) ? ` (${fmt(cal.rms_px)} px rms)` : ''}` : 'no hand-eye calibration yet';
  if (armLinkDown()) {
    // The driver is gone: nothing can run, and what was approved before must be approved again.
    parts.push(el('p', { class: 'warn', id: 'link-lost' },
      `The arm's driver is disconnected (${doc.link.reason || 'no word from it'}). Nothing moves until it is back; vlink reconnects by itself, and every plan from before must be planned and approved again. Planning, approving, executing and the calibration run wait for it: their buttons come back with the driver. Use the arm's own stop if it is moving.`));
  }
  if (doc.joints.estopped) {
    parts.push(el('p', { class: 'warn' }, 'The arm was e-stopped and holds where it is.'));
    parts.push(techOnly(button('Release the e-stop (nothing moves)', { id: 'do-release' },
      (e) => act(e.target, () => api('POST', '/api/estop/release'), 'E-stop released: plan before anything moves.'))));
  }
  // After an execution, the next move: planned again on the same accepted angle, or measured again.
  const nextMove = () => {
    if (doc.joints.estopped || !wf.recovery) return [];
    const again = button('Recover the angle again', { id: 'do-recover' }, (e) => act(e.target, () => api('POST', '/api/recovery')));
    if (!wf.recovery.accepted) return [el('p', {}, 'The recovered angle is no longer accepted: measure it again.'), techOnly(again)];
    return [techOnly(el('div', {}, whileLinked(planForm()), again))];
  };
  switch (wf.phase) {
    case 'normal':
      parts.push(el('h2', {}, 'The arm is healthy'), tagWatch(), el('p', {}, `The cell compares commanded and encoder angles. ${calText[0].toUpperCase()}${calText.slice(1)}.`));
      parts.push(el('p', {}, 'The calibration run: the arm visits about 25 poses near where it is, holding still at each while the camera looks at the tag. You preview the motion and approve it, as any plan.'));
      parts.push(techOnly(calibrationRunButton(cal ? 'Plan the calibration run again' : 'Plan the calibration run', { class: 'primary big' })));
      break;
    case 'fault_suspected': {
      const sj = wf.suspected_joint;
      parts.push(el('h2', { class: 'warn' }, `Fault suspected on joint ${sj}`),
        el('p', {}, 'Commanded and encoder angles disagree; the arm holds. Confirm which joint is broken.'));
      const picks = el('div', { class: 'joint-picks' },
        ...[1, 2, 3, 4, 5, 6].map((j) => el('button', { type: 'button', class: j === sj ? 'pick selected' : 'pick', dataset: { joint: String(j) },
          on: { click: (e) => { for (const b of picks.children) b.classList.toggle('selected', b === e.target); confirmBtn.textContent = `Confirm joint ${j}`; confirmBtn.dataset.joint = String(j); } } }, `${j}`)));
      const confirmBtn = button(`Confirm joint ${sj}`, { class: 'primary big', id: 'do-confirm', dataset: { joint: String(sj) } },
        (e) => act(e.target, () => api('POST', '/api/fault/confirm', { joint: Number(e.target.dataset.joint) })));
      parts.push(techOnly(el('div', {}, picks, confirmBtn)));
      break;
    }
    case 'joint_confirmed':
      parts.push(el('h2', {}, `Joint ${wf.confirmed_joint} confirmed broken`));
      if (cal) {
        parts.push(el('p', {}, `Reuse the ${calText} (made while the arm was healthy).`),
          techOnly(button('Use the calibration', { class: 'primary big', id: 'do-use-calibration' },
            (e) => act(e.target, () => api('POST', '/api/calibration/hand-eye')))));
      } else {
        // No button that can only be refused: say who can fix it, and how.
        parts.push(el('p', { class: 'warn', id: 'no-calibration' }, 'No hand-eye calibration exists, and a broken arm cannot visit calibration poses.'),
          el('p', {}, 'In the simulated cell, a trainer clears the fault (Trainer tab), a technician calibrates the healthy arm, and the trainer stages the fault again. On a real cell the calibration is made while the arm is healthy: until the joint is repaired, the camera cannot recover its angle.'));
      }
      break;
    case 'calibrated':
      parts.push(el('h2', {}, `Recover joint ${wf.confirmed_joint}'s angle`), tagWatch(),
        el('p', {}, `The camera's next 30 frames, through the ${calText}, fit the locked angle.`));
      parts.push(techOnly(el('div', { class: 'buttons' },
        button('Recover the angle', { class: 'primary big', id: 'do-recover' },
          (e) => act(e.target, () => api('POST', '/api/recovery'))),
        lookButton('Look from several views'))));
      parts.push(el('p', { class: 'muted' }, 'If the camera cannot see the tag from here, "Look from several views" moves the healthy joints a little (you approve the motion first) and recovers the angle from every view.'));
      break;
    case 'angle_recovered':
    case 'angle_accepted':
      parts.push(...recoveryView(wf));
      if (wf.phase === 'angle_recovered') {
        parts.push(techOnly(el('div', { class: 'buttons' },
          button(`Accept ${fmt(wf.recovery.angle_deg, 2)}°`, { class: 'primary big', id: 'do-accept' },
            (e) => act(e.target, () => api('POST', '/api/recovery/accept'))),
          button('Recover again', { id: 'do-recover' }, (e) => act(e.target, () => api('POST', '/api/recovery'))),
          lookButton(wf.recovery.look_advised ? 'Narrow it: look from several views' : 'Look from several views',
            wf.recovery.look_advised ? { class: 'primary' } : {}))));
      } else parts.push(techOnly(whileLinked(planForm())));
      break;
    case 'plan_previewed':
      parts.push(...planDecision(wf));
      break;
    case 'approved':
      // Approve and execute are two acts. Where the approve button was (under the finger that
      // held it) stands only text; Execute sits below, takes its own fresh press, and the
      // approval can be withdrawn instead.
      parts.push(el('h2', {}, `${wf.current_plan} approved`),
        el('p', { class: 'approved-note' }, 'Executing moves the arm along the adapted plan at the speed it was planned for. The e-stop stays one tap away. Lift your finger, then press Execute when the cell is clear.'));
      parts.push(techOnly(el('div', { class: 'buttons execute-row' },
        button('Withdraw approval', { id: 'do-withdraw' },
          (e) => act(e.target, () => api('POST', `/api/plans/${wf.current_plan}/withdraw`), 'Approval withdrawn: the plan is a preview again.')),
        whileLinked(freshPress(button('Execute', { class: 'primary big', id: 'do-execute' }),
          (b) => act(b, () => api('POST', `/api/plans/${wf.current_plan}/execute`)))))));
      break;
    case 'executing':
      parts.push(el('h2', {}, S.plan?.plans?.kind === 'calibration' && S.planId === wf.current_plan
        ? `Calibrating: ${wf.current_plan} visits ${S.plan.plans.poses_deg.length} poses`
        : S.plan?.plans?.kind === 'look' && S.planId === wf.current_plan
          ? `Looking: ${wf.current_plan} visits ${S.plan.plans.poses_deg.length - 1} views` : `Executing ${wf.current_plan}`), tagWatch(), el('div', { class: 'progress' }, el('span', { id: 'progress-fill' })),
        el('p', { id: 'progress-text', class: 'mono' }), el('p', {}, 'Tap E-STOP to stop the arm at once.'));
      break;
    case 'verified': {
      const v = wf.verification || {};
      parts.push(el('h2', { class: 'good' }, 'Verified: the camera agrees the arm ran the plan to its end'), tagWatch(),
        el('p', {}, `The camera saw the tag in ${v.frames} frames of the execution; it was ${fmt(v.median_px, 1)} px (median, worst ${fmt(v.max_px, 1)} px) from where the calibration and the recovered angle put it, and the tool ${fmt(v.tool_vs_model_mm, 1)} mm (median) from where the model does (tolerance ${fmt(v.tolerance_mm, 0)} mm).`),
        el('p', { id: 'verified-end' }, `The arm ended on the plan's last waypoint (${fmt(v.end_joint_error_deg, 3)}°), the tool ${fmt(v.end_error_mm, 1)} mm from that waypoint's target by the model`
          + (Number.isFinite(v.end_camera_error_mm) ? `; the camera puts it ${fmt(v.end_camera_error_mm, 1)} mm from it.` : '; the camera does not see the tag there.')),
        ...(v.grips || []).map((g) => el('p', { class: 'verified-grip', dataset: { at: g.at } },
          `${g.at === 'grip' ? 'The grip at the pick point' : 'The release at the place point'}: `
          + (Number.isFinite(g.camera_error_mm)
            ? `the camera saw the tag in ${g.camera_frames} frames at rest there and puts the tool ${fmt(g.camera_error_mm, 1)} mm from the point.`
            : `not seen by the camera (${g.camera_frames} frames with the tag at rest there, 5 needed): the encoders and the model vouch for it.`))));
      parts.push(...nextMove());
      break;
    }
    case 'aborted':
      parts.push(el('h2', { class: 'warn' }, 'Aborted'), el('p', {}, sentence(wf.abort_reason) || 'The plan was stopped.'), tagWatch());
      // The camera lost the tag during the run: measuring again needs it back first.
      if (/saw the tag in \d+ frames/.test(wf.abort_reason || '')) parts.push(el('p', { id: 'tag-way-back' }, tagWayBack()));
      parts.push(...nextMove());
      // A calibration run that stopped or failed its gates: planned again from where the arm is.
      if (!wf.recovery && !wf.confirmed_joint && !doc.joints.estopped) {
        parts.push(techOnly(calibrationRunButton('Plan the calibration run again')));
      }
      break;
    default:
      parts.push(el('p', {}, `State: ${wf.phase}`));
  }
  if (isTrainer() && ['normal', 'verified', 'aborted'].includes(wf.phase)) {
    parts.push(el('p', { class: 'muted' }, 'Trainer: stage a fault or a scenario in the Trainer tab.'));
  }
  box.replaceChildren(...parts.filter(Boolean));
  // A new card starts at the top of its panel: its heading and its reason are what to read first.
  const card = `${wf.phase}|${wf.current_plan}|${S.plan?.id === wf.current_plan}|${doc.joints.estopped}`;
  if (card !== S.cardKey) {
    S.cardKey = card;
    const tab = box.closest('.tab');
    if (tab) tab.scrollTop = 0;
    if (window.matchMedia('(max-width: 600px)').matches) box.closest('.panel')?.scrollIntoView({ block: 'start' });
  }
  keepOffTheHold(box);
  renderProgress(doc);
  renderTagWatch(doc);
  const rc = box.querySelector('.recovery-chart');
  if (rc && wf.recovery?.history?.length) recoveryChart(rc, wf.recovery.history);
}

/** The place of the camera's warning on a card (filled by renderTagWatch at each state). */
function tagWatch() {
  return el('p', { id: 'tag-watch', class: 'warn', role: 'status', hidden: true });
}

function recoveryView(wf) {
  const r = wf.recovery;
  const best = r.ranking?.[0];
  return [
    el('h2', {}, `Joint ${r.joint}: ${fmt(r.angle_deg, 3)}° ± ${fmt(r.ci95_deg, 3)}°`),
    el('p', {}, `From ${r.frames_used} camera frames in ${r.configurations ?? 1} ${(r.configurations ?? 1) === 1 ? 'view' : 'views'} of the arm (95 % interval). ${r.accepted ? 'Accepted.' : 'Check it before accepting.'}`
      + (best && best.joint !== r.joint ? ` Warning: the camera's view is explained best by joint ${best.joint}, not ${r.joint}.` : '')),
    ...(r.look_advised && !r.accepted ? [el('p', { class: 'warn', id: 'look-advised' }, `The interval is wider than 0.1°: a look motion adds views and narrows it.`)] : []),
    el('div', { class: 'chart recovery-chart' }),
    el('table', { class: 'ranking' },
      el('thead', {}, el('tr', {}, el('th', {}, 'Hypothesis'), el('th', {}, 'Fit (px rms)'), el('th', {}, 'Angle'))),
      el('tbody', {}, ...(r.ranking || []).map((h) => el('tr', { class: h.joint === r.joint ? 'confirmed' : '' },
        el('td', {}, `joint ${h.joint}`), el('td', { class: 'mono' }, fmt(h.score, 2)), el('td', { class: 'mono' }, `${fmt(h.angle_deg, 2)}°`))))),
  ];
}

function xyzInputs(name, value) {
  return el('fieldset', { class: 'xyz', dataset: { name } }, el('legend', {}, `${name} (m)`),
    ...['x', 'y', 'z'].map((a, i) => el('label', {}, a, el('input', { type: 'number', step: '0.001', inputmode: 'decimal', value: String(value?.[i] ?? 0), dataset: { axis: String(i) } }))));
}

/** The task the form starts from: the current plan's (as the server keeps it), this page's last, or A to C. */
function defaultTask() {
  const planned = S.plan && S.plan.id === S.state?.workflow?.current_plan ? S.plan.plans.request : null;
  // A calibration run's or a look's request is not a task the form plans.
  if (planned && (planned.task === 'pick_and_place' || planned.task === 'point_to_point')) return planned;
  if (S.task) return S.task;
  const p = S.scenarios?.points_m;
  return { task: 'pick_and_place', pick_m: p?.A || [0.16, -0.25, 0.02], place_m: p?.C || [-0.16, -0.5, 0.03] };
}

function planForm() {
  const t = defaultTask();
  const kind = el('select', { id: 'plan-task' }, el('option', { value: 'pick_and_place' }, 'pick and place'), el('option', { value: 'point_to_point' }, 'point to point'));
  kind.value = t.task;
  const pick = xyzInputs('pick', t.pick_m || defaultTask().pick_m);
  const place = xyzInputs('place', t.place_m || [-0.16, -0.5, 0.03]);
  const target = xyzInputs('target', t.target_m || [0.2, -0.45, 0.02]);
  const speed = el('input', { id: 'plan-speed', type: 'number', min: '1', max: '100', step: '1', value: String(Math.round((t.speed_scale ?? 0.1) * 100)), inputmode: 'numeric' });
  const sync = () => {
    const p2p = kind.value === 'point_to_point';
    pick.hidden = p2p;
    place.hidden = p2p;
    target.hidden = !p2p;
  };
  kind.addEventListener('change', sync);
  sync();
  const setXyz = (fs, v) => v && [...fs.querySelectorAll('input')].forEach((i, k) => (i.value = String(v[k])));
  const preset = el('select', { id: 'plan-preset' }, el('option', { value: '' }, 'the paper\'s tasks…'),
    ...(S.scenarios?.scenarios || []).map((sc) => el('option', { value: sc.id }, sc.title)));
  preset.addEventListener('change', () => {
    const sc = S.scenarios?.scenarios.find((x) => x.id === preset.value);
    if (!sc) return;
    kind.value = sc.task.task;
    setXyz(pick, sc.task.pick_m);
    setXyz(place, sc.task.place_m);
    setXyz(target, sc.task.target_m);
    sync();
  });
  const read = (fs) => [...fs.querySelectorAll('input')].map((i, k) => numberFrom(i, `${fs.dataset.name} ${'xyz'[k]}`));
  const submit = button('Preview plan', { class: 'primary big', id: 'do-plan' }, (e) => {
    let body;
    try {
      body = kind.value === 'point_to_point'
        ? { task: 'point_to_point', target_m: read(target) }
        : { task: 'pick_and_place', pick_m: read(pick), place_m: read(place) };
      body.speed_scale = numberFrom(speed, 'The speed') / 100;
    } catch (err) {
      return refuse(e.target, err.message);
    }
    S.task = body;
    return act(e.target, () => api('POST', '/api/plans', body));
  });
  return el('div', { class: 'plan-form' }, el('h3', {}, 'Plan the task for the locked arm'),
    el('label', {}, 'Task ', kind, preset), pick, place, target, el('label', {}, 'Speed (% of the limits) ', speed), submit);
}

function planWords(name, p) {
  const r = p.report;
  const lines = [];
  lines.push(`${name}: ${r.ok ? 'passes validation' : 'fails validation'}.`);
  if (Number.isFinite(r.task_position_error_mm)) lines.push(`Grip and release within ${fmt(r.task_position_error_mm, 2)} mm of the points;`);
  if (Number.isFinite(r.max_axis_error_deg)) lines.push(`approach axis at most ${fmt(r.max_axis_error_deg, 1)}° from vertical;`);
  lines.push(`${fmt(r.duration_secs, 1)} s, tool at most ${fmt(r.max_tool_speed_mm_s, 0)} mm/s.`);
  if (Number.isFinite(r.min_clearance_mm)) lines.push(`Closest to the table: ${fmt(r.min_clearance_mm, 0)} mm (${r.min_clearance_part}).`);
  return lines.join(' ');
}

function planDecision(wf) {
  const doc = S.plan;
  if (!doc || S.planId !== wf.current_plan) {
    return [el('h2', {}, `${wf.current_plan} previewed`), el('p', { class: 'muted' }, 'Loading the plan…')];
  }
  const a = doc.plans.adapted;
  if (doc.plans.kind === 'calibration') return calibrationDecision(wf, doc);
  if (doc.plans.kind === 'look') return lookDecision(wf, doc);
  // A refused plan says so first, with its reason, then what to do next.
  const parts = doc.ok
    ? [el('h2', {}, `${wf.current_plan} previewed`)]
    : [el('h2', { class: 'refused', id: 'plan-heading' }, `${wf.current_plan} refused`),
      el('p', { class: 'warn', id: 'refusal-reason' }, `Why: ${a.report.reasons?.[0] || 'it fails validation'}.`)];
  parts.push(el('p', {}, planWords('The adapted plan', a)));
  if (a.report.reasons?.length) parts.push(el('ul', { class: 'reasons' }, ...a.report.reasons.map((x) => el('li', {}, x))));
  if (a.report.notes?.length) parts.push(el('ul', { class: 'notes' }, ...a.report.notes.map((x) => el('li', {}, x))));
  const u = doc.plans.unadapted?.report;
  if (u && Number.isFinite(u.task_position_error_mm)) {
    parts.push(el('p', { class: 'muted' }, `Without adapting, the locked arm would miss by ${fmt(u.task_position_error_mm, 0)} mm (the yellow path).`));
  }
  if (!isTech()) {
    parts.push(el('p', { class: 'muted' }, 'A technician approves plans; you are watching.'));
  } else if (!doc.ok) {
    parts.push(el('p', { class: 'warn' }, 'This plan failed validation: it cannot be approved.'));
    const offer = doc.plans.offer;
    if (!offer) parts.push(...suggestion(doc));
    if (offer) {
      // A nearby task that validates: planned only when the technician asks, as a new preview to
      // check and approve like any other.
      // The offer carries the request's own fields (the absent ones are left out).
      const { task, pick_m, place_m, target_m, speed_scale } = offer;
      const body = { task, pick_m, place_m, target_m, speed_scale };
      parts.push(el('div', { class: 'offer', id: 'plan-offer' },
        el('p', {}, `vlink found a task nearby that validates: ${offer.detail}.`),
        whileLinked(button(`Preview it (${offer.task === 'point_to_point' ? 'target' : 'place'} moved ${fmt(offer.moved_mm, 0)} mm)`, { class: 'primary big', id: 'do-plan-offer' }, (e) => {
          S.task = body;
          return act(e.target, () => api('POST', '/api/plans', body));
        }))));
    }
    parts.push(whileLinked(planForm()));
  } else {
    parts.push(whileLinked(holdButton(doc)), whileLinked(el('details', {}, el('summary', {}, 'Plan again instead'), planForm())));
  }
  return parts;
}

/** The calibration run's preview: its poses, its time, its checks, and the approval. */
function calibrationDecision(wf, doc) {
  const a = doc.plans.adapted;
  const r = a.report;
  const n = doc.plans.poses_deg.length;
  const parts = [el('h2', doc.ok ? {} : { class: 'refused', id: 'plan-heading' },
    `${wf.current_plan}: calibration run ${doc.ok ? 'previewed' : 'refused'}`)];
  parts.push(el('p', {}, `The arm visits ${n} poses near where it is, holding still ${fmt(doc.plans.request.hold_secs, 1)} s at each while the camera looks at the tag, and comes back: ${fmt(r.duration_secs, 0)} s at ${fmt(100 * doc.plans.request.speed_scale, 0)} % speed, tool at most ${fmt(r.max_tool_speed_mm_s, 0)} mm/s, closest to the table ${fmt(r.min_clearance_mm, 0)} mm (${r.min_clearance_part}). Play it in the 3D view before approving.`));
  if (r.reasons?.length) parts.push(el('ul', { class: 'reasons' }, ...r.reasons.map((x) => el('li', {}, x))));
  if (!isTech()) parts.push(el('p', { class: 'muted' }, 'A technician approves the run; you are watching.'));
  else if (!doc.ok) parts.push(el('p', { class: 'warn' }, 'This run failed validation: it cannot be approved. Move the arm with its pendant and plan it again.'),
    calibrationRunButton('Plan the calibration run again'));
  else parts.push(whileLinked(holdButton(doc)), calibrationRunButton('Plan it again'));
  return parts.filter(Boolean);
}

/** The look motion's preview: its views, its time, its checks, and the approval. */
function lookDecision(wf, doc) {
  const p = doc.plans;
  const r = p.adapted.report;
  const parts = [el('h2', doc.ok ? {} : { class: 'refused', id: 'plan-heading' },
    `${wf.current_plan}: look motion ${doc.ok ? 'previewed' : 'refused'}`)];
  parts.push(el('p', {}, `Joint ${p.joint} stays at ${fmt(p.planned_with_deg, 2)}° (never commanded). The healthy joints visit ${p.poses_deg.length - 1} views within ${fmt(p.request.reach_deg, 0)}° of where they are, holding still ${fmt(p.request.hold_secs, 1)} s at each (and here first), and come back: ${fmt(r.duration_secs, 0)} s at ${fmt(100 * p.request.speed_scale, 0)} % speed, tool at most ${fmt(r.max_tool_speed_mm_s, 0)} mm/s, closest to the table ${fmt(r.min_clearance_mm, 0)} mm (${r.min_clearance_part}). The camera sees the tag from each view for any angle of joint ${p.joint} from ${fmt(p.range_deg[0], 1)}° to ${fmt(p.range_deg[1], 1)}°.`));
  if (r.reasons?.length) parts.push(el('ul', { class: 'reasons' }, ...r.reasons.map((x) => el('li', {}, x))));
  if (!isTech()) parts.push(el('p', { class: 'muted' }, 'A technician approves the look; you are watching.'));
  else if (!doc.ok) parts.push(el('p', { class: 'warn' }, 'This look failed validation: it cannot be approved.'), lookButton('Plan the look again'));
  else parts.push(whileLinked(holdButton(doc)), lookButton('Plan it again'));
  return parts.filter(Boolean);
}

/**
 * A button that acts only on a press that began on it: a pointer that went down on it (after it
 * was drawn, and after it is armed) and comes up on it, or Enter or Space pressed and released on
 * it. A release or a click alone does nothing: a finger that held another button where this one
 * is drawn now cannot set it off.
 */
function freshPress(b, onPress, armMs = 600) {
  let down = null;
  let armed = false;
  b.disabled = true;
  setTimeout(() => { armed = true; b.disabled = false; }, armMs);
  b.addEventListener('click', (ev) => { ev.preventDefault(); ev.stopImmediatePropagation(); }, true);
  b.addEventListener('pointerdown', (ev) => { if (armed) down = ev.pointerId; });
  b.addEventListener('pointerup', (ev) => {
    const ours = armed && down === ev.pointerId;
    down = null;
    if (ours && !b.disabled && b.isConnected) onPress(b);
  });
  for (const ev of ['pointercancel', 'pointerleave']) b.addEventListener(ev, () => { down = null; });
  let key = null;
  b.addEventListener('keydown', (ev) => {
    if ((ev.key === ' ' || ev.key === 'Enter') && !ev.repeat) {
      ev.preventDefault();
      key = armed ? ev.key : null;
    }
  });
  b.addEventListener('keyup', (ev) => {
    if (ev.key === key && !b.disabled && b.isConnected) onPress(b);
    key = null;
  });
  return b;
}

/**
 * After a hold completed, the same pointer's release (and the click it makes) is swallowed, and
 * so is any click in the next half second: whatever the page drew under the finger by then
 * receives nothing.
 */
const quiet = { pointer: null, until: 0 };
for (const type of ['pointerup', 'pointercancel']) {
  window.addEventListener(type, (ev) => {
    if (quiet.pointer !== null && ev.pointerId === quiet.pointer) {
      quiet.pointer = null;
      quiet.until = performance.now() + 500;
      ev.stopImmediatePropagation();
      ev.preventDefault();
    }
  }, true);
}
for (const type of ['click', 'mouseup', 'touchend']) {
  window.addEventListener(type, (ev) => {
    if (quiet.pointer !== null || performance.now() < quiet.until) {
      ev.stopImmediatePropagation();
      if (ev.cancelable) ev.preventDefault();
    }
  }, true);
}

/**
 * What to try when a refused plan has no offer: for a pick-and-place, the paper's own nearer
 * place (A to B), as a preview of its own; otherwise where to move the task.
 */
function suggestion(doc) {
  const pts = S.scenarios?.points_m;
  // The task as the server keeps it with the plan (whichever tablet asked for it).
  const asked = doc.plans.request || S.task;
  const speed = asked?.speed_scale ?? 0.1;
  const pickPlace = (asked?.task ?? 'pick_and_place') === 'pick_and_place';
  if (!pts?.A || !pts?.B || !pickPlace) {
    return [el('p', { id: 'plan-suggestion' }, 'No task within 5 cm of this one validates: move the target nearer the base, or lower the speed, and plan again.')];
  }
  const body = { task: 'pick_and_place', pick_m: pts.A, place_m: pts.B, speed_scale: speed };
  return [el('div', { class: 'offer', id: 'plan-suggestion' },
    el('p', {}, `No place within 5 cm of this one validates. The arm reaches nearer its base: the paper's fallback is to place at B (${pts.B.map((v) => fmt(v, 2)).join(', ')}) m instead.`),
    whileLinked(button('Preview pick at A, place at B', { class: 'primary big', id: 'do-plan-ab' }, (e) => {
      S.task = body;
      return act(e.target, () => api('POST', '/api/plans', body));
    })))];
}

/**
 * Execute is never drawn where the finger that held "approve" may still be: when its row would
 * cross that rectangle (the panels scroll differently at each size), it is pushed below it.
 */
function keepOffTheHold(box) {
  const exec = box.querySelector('#do-execute');
  const held = S.heldRect;
  if (!exec || !held) return;
  const row = exec.closest('.execute-row') || exec;
  const r = row.getBoundingClientRect();
  const crosses = r.left < held.right && held.left < r.right && r.top < held.bottom + 24 && held.top < r.bottom;
  if (crosses) row.style.setProperty('margin-top', `${Math.ceil(held.bottom + 24 - r.top) + 28}px`);
}

/** Approve is hold-to-confirm: 1.5 s of pressure, and it names what it approves. */
function holdButton(doc) {
  const short = doc.hash.slice(0, 12);
  const asked = (doc.plans.request || S.task)?.task;
  const what = asked === 'calibration_run' ? 'calibration run' : asked === 'point_to_point' ? 'point to point' : 'pick and place';
  const fill = el('span', { class: 'fill' });
  const label = el('span', { class: 'label' }, `Hold to approve ${doc.id} (${what}, hash ${short})`);
  const b = el('button', { type: 'button', class: 'hold big', id: 'do-approve', dataset: { hash: doc.hash } }, fill, label);
  let timer = null;
  let pointer = null;
  let since = 0;
  const cancel = () => {
    if (timer && performance.now() - since < HOLD_MS) {
      // Let go early: nothing approved, and the button says how it works.
      let hint = b.parentElement?.querySelector('.hold-hint');
      if (!hint && b.parentElement) {
        hint = el('p', { class: 'hold-hint warn', role: 'status' });
        b.after(hint);
      }
      if (hint) hint.textContent = `Not approved: keep holding for ${HOLD_MS / 1000} s, until the bar is full.`;
    }
    clearTimeout(timer);
    timer = null;
    b.classList.remove('holding');
  };
  const start = (ev) => {
    ev.preventDefault();
    if (timer || b.disabled) return;
    pointer = ev.pointerId ?? null;
    since = performance.now();
    b.classList.add('holding');
    timer = setTimeout(async () => {
      timer = null;
      b.classList.remove('holding');
      // The card was drawn again during the hold (the plan changed, the arm's driver was lost):
      // this button is no longer on the page and what it would approve is stale. Nothing fires.
      if (!b.isConnected) return;
      // The hold is done: the release that follows belongs to nothing, and where the finger is
      // nothing that moves the arm may be drawn (renderAction keeps Execute off this rectangle).
      if (pointer !== null) quiet.pointer = pointer;
      S.heldRect = b.getBoundingClientRect();
      await act(b, () => api('POST', `/api/plans/${doc.id}/approve`, { hash: doc.hash }), `Approved ${doc.id}.`);
    }, HOLD_MS);
  };
  b.addEventListener('pointerdown', start);
  for (const ev of ['pointerup', 'pointerleave', 'pointercancel']) b.addEventListener(ev, cancel);
  b.addEventListener('keydown', (ev) => { if ((ev.key === ' ' || ev.key === 'Enter') && !ev.repeat) start(ev); });
  b.addEventListener('keyup', cancel);
  b.addEventListener('contextmenu', (ev) => ev.preventDefault());
  return b;
}

function renderProgress(doc) {
  const ex = doc.joints.executing;
  const fill = $('#progress-fill');
  if (!fill || !ex) return;
  fill.style.width = `${Math.round(ex.fraction * 100)}%`;
  $('#progress-text').textContent = `${fmt(ex.t_secs, 1)} of ${fmt(ex.duration_secs, 1)} s (${Math.round(ex.fraction * 100)} %)`;
}

// ---------- the plan ----------
async function loadPlan(id) {
  S.planId = id;
  if (!id) {
    S.plan = null;
    scene?.setPaths(null);
    scene?.setGhost(null);
    $('#scrub').hidden = true;
    $('#plan-summary').replaceChildren(el('p', { class: 'muted' }, 'No plan yet.'));
    return;
  }
  try {
    const doc = await api('GET', `/api/plans/${id}`);
    if (S.planId !== id) return;
    S.plan = doc;
    showPlan(doc);
    if (S.state) onState(S.state, true);
  } catch (e) {
    toast(`${id}: ${e.message}`);
  }
}

function showPlan(doc) {
  const { healthy, unadapted, adapted } = doc.plans;
  scene?.setPaths(doc.plans);
  $('#plan-summary').replaceChildren(
    el('p', {}, el('b', {}, `${doc.id}`), ` · ${doc.status || ''} · hash ${doc.hash.slice(0, 12)}`),
    ...(doc.plans.kind === 'calibration' || doc.plans.kind === 'look'
      ? [el('p', { class: 'path adapted' }, planWords(doc.plans.kind === 'look' ? `Look motion, ${doc.plans.poses_deg.length - 1} views` : `Calibration run, ${doc.plans.poses_deg.length} poses`, adapted))]
      : [el('p', { class: 'path healthy' }, planWords('Healthy arm', healthy)),
        el('p', { class: 'path unadapted' }, planWords('Locked arm, unadapted', unadapted)),
        el('p', { class: 'path adapted' }, planWords('Locked arm, adapted', adapted))]),
  );
  const visible = !$('.tab[data-tab="plan"]').hidden;
  if (visible) drawPlanCharts();
  setScrub(0);
  if (S.state) showPreview(S.state.workflow || {});
}

/**
 * The preview (the ghost arm and its Play bar) is for deciding: shown while a plan is previewed
 * or approved, gone while it runs and after, when the live arm is what to watch.
 */
function showPreview(wf) {
  const deciding = ['plan_previewed', 'approved'].includes(wf.phase) && S.plan && S.planId === wf.current_plan
    && S.plan.plans.adapted.waypoints.length >= 2;
  if ($('#scrub').hidden !== !deciding) $('#scrub').hidden = !deciding;
  if (!deciding) {
    if (playing) stopPlaying();
    if (scene?.ghost?.visible) scene.setGhost(null);
  } else if (scene?.ghost && !scene.ghost.visible) setScrub(Number($('#scrub-t').value) / 1000);
}

function drawPlanCharts() {
  const doc = S.plan;
  if (!doc || doc.plans.adapted.waypoints.length < 2) return;
  jointsChart($('#chart-joints'), doc.plans.adapted);
  rpyChart($('#chart-rpy'), doc.plans.adapted, doc.plans.unadapted);
}

function ghostAt(t) {
  const wps = S.plan?.plans.adapted.waypoints;
  if (!wps?.length) return null;
  let lo = 0;
  let hi = wps.length - 1;
  if (t <= wps[0].t_secs) return wps[0].q_deg;
  if (t >= wps[hi].t_secs) return wps[hi].q_deg;
  while (hi - lo > 1) {
    const mid = (lo + hi) >> 1;
    if (wps[mid].t_secs <= t) lo = mid;
    else hi = mid;
  }
  const a = wps[lo];
  const b = wps[hi];
  const f = (t - a.t_secs) / Math.max(1e-9, b.t_secs - a.t_secs);
  return a.q_deg.map((q, i) => q + f * (b.q_deg[i] - q));
}

function setScrub(fraction) {
  const wps = S.plan?.plans.adapted.waypoints;
  if (!wps?.length) return;
  const t = fraction * wps[wps.length - 1].t_secs;
  scene?.setGhost(ghostAt(t));
  $('#scrub-t').value = String(Math.round(fraction * 1000));
  $('#scrub-label').textContent = `${fmt(t, 1)} s`;
}

$('#scrub-t').addEventListener('input', (e) => {
  stopPlaying();
  setScrub(Number(e.target.value) / 1000);
});
let playing = false;
function stopPlaying() {
  playing = false;
  $('#play').textContent = 'Play';
}
$('#play').addEventListener('click', () => {
  const wps = S.plan?.plans.adapted.waypoints;
  if (!wps?.length) return;
  playing = !playing;
  $('#play').textContent = playing ? 'Pause' : 'Play';
  const duration = wps[wps.length - 1].t_secs;
  // Played four times faster than planned.
  let last = performance.now();
  let f = Number($('#scrub-t').value) / 1000;
  if (f >= 1) f = 0;
  const step = (now) => {
    if (!playing) return;
    f += ((now - last) / 1000) * 4 / Math.max(duration, 1e-6);
    last = now;
    if (f >= 1) {
      f = 1;
      playing = false;
      $('#play').textContent = 'Play';
    }
    setScrub(f);
    if (playing) requestAnimationFrame(step);
  };
  requestAnimationFrame(step);
});

// ---------- tabs ----------
for (const t of document.querySelectorAll('.tabs [role=tab]')) {
  t.addEventListener('click', () => {
    for (const u of document.querySelectorAll('.tabs [role=tab]')) u.setAttribute('aria-selected', String(u === t));
    for (const p of document.querySelectorAll('.tab')) p.hidden = p.dataset.tab !== t.dataset.tab;
    if (t.dataset.tab === 'plan') drawPlanCharts();
    if (t.dataset.tab === 'joints' && S.state) renderJoints(S.state);
    if (t.dataset.tab === 'audit') loadAudit();
  });
}

// ---------- trainer ----------
$('#fault-kind').addEventListener('change', (e) => {
  $('#fault-angle').value = e.target.value === 'locked' ? '50' : '3';
  $('#fault-angle').previousSibling.textContent = e.target.value === 'locked' ? 'Angle (deg) ' : 'Offset (deg) ';
});
$('#fault-form').addEventListener('submit', (ev) => {
  ev.preventDefault();
  const joint = Number($('#fault-joint').value);
  const kind = $('#fault-kind').value;
  let v;
  try {
    v = numberFrom($('#fault-angle'), kind === 'locked' ? 'The angle' : 'The offset');
  } catch (err) {
    return refuse(ev.submitter, err.message);
  }
  const body = kind === 'locked' ? { joint, kind, angle_deg: v } : { joint, kind, offset_deg: v };
  act(ev.submitter, () => api('POST', '/api/faults', body), `Fault staged on joint ${joint}.`);
});
$('#fault-clear').addEventListener('click', (e) => act(e.target, () => api('DELETE', '/api/faults'), 'Fault cleared.'));
// A trainer's exercise: the simulated camera loses the tag (as under a hand) until uncovered.
$('#sim-lens').addEventListener('click', (e) => {
  const covered = !S.state?.camera?.lens_covered;
  act(e.target, () => api('POST', '/api/sim/camera', { covered }), covered ? 'The simulated camera is covered: it sees no tag.' : 'The simulated camera is uncovered.');
});
$('#sim-reset').addEventListener('click', (e) => act(e.target, () => api('POST', '/api/sim/reset'), 'The simulated arm is back at home, with no fault.'));

function renderScenarios() {
  const box = $('#scenarios');
  box.replaceChildren(...(S.scenarios?.scenarios || []).map((s) => el('div', { class: 'scenario' },
    el('span', {}, s.title),
    button('Stage', { dataset: { scenario: s.id } }, (e) => {
      S.task = s.task;
      return act(e.target, async () => {
        await api('POST', '/api/sim/reset');
        return api('POST', '/api/faults', s.fault);
      }, `Staged from home: ${s.title}.`);
    }))));
}

$('#sweep-run').addEventListener('click', async (e) => {
  const r = await act(e.target, () => api('POST', '/api/sweep'));
  if (!r) return;
  const angles = r.angles_deg;
  const byJoint = new Map();
  for (const c of r.cells) {
    if (!byJoint.has(c.joint)) byJoint.set(c.joint, new Map());
    byJoint.get(c.joint).set(Math.round(c.angle_deg), c);
  }
  const detail = el('p', { class: 'sweep-detail', role: 'status' }, `Tap a cell for its reason. ${r.cells.filter((c) => c.success).length} of ${r.cells.length} succeed; computed in ${fmt(r.secs, 2)} s.`);
  const table = el('table', { class: 'heat' },
    el('thead', {}, el('tr', {}, el('th', {}, 'joint \\ angle'), ...angles.map((a) => el('th', {}, `${a}°`)))),
    el('tbody', {}, ...[...byJoint.entries()].map(([j, row]) => el('tr', {}, el('th', {}, `${j}`),
      ...angles.map((a) => {
        const c = row.get(Math.round(a));
        if (!c) return el('td');
        const paper = c.paper_success === null || c.paper_success === undefined ? '' : c.paper_success ? 'paper ✓' : 'paper ✗';
        return el('td', { class: c.success ? 'ok' : 'fail', title: c.reason, dataset: { joint: String(j), angle: String(a) },
          on: { click: () => {
            detail.textContent = `Joint ${j} at ${a}°: ${c.success ? 'succeeds' : c.reason}${paper ? ` (${paper})` : ''}`;
            detail.scrollIntoView({ block: 'nearest' });
          } } },
        el('span', {}, c.success ? '✓' : '✗'), paper ? el('small', {}, paper) : null);
      })))));
  // The reason is above the table: a tap on any cell shows it where the eye already is.
  $('#sweep').replaceChildren(detail, table);
});

// ---------- audit ----------
const AUDIT_WORDS = {
  login: 'logged in',
  logout: 'logged out',
  user_added: 'added a user',
  fault_staged: 'staged a fault',
  fault_cleared: 'cleared the fault',
  sim_reset: 'reset the simulated arm',
  fault_suspected: 'suspected a fault',
  joint_confirmed: 'confirmed the broken joint',
  calibrated: 'calibrated hand-eye',
  calibration_reused: 'reused the calibration',
  angle_recovered: 'recovered the angle',
  angle_accepted: 'accepted the angle',
  plan_previewed: 'previewed a plan',
  plan_approved: 'approved a plan',
  plan_approval_withdrawn: 'withdrew an approval',
  plan_executing: 'started a plan',
  plan_aborted: 'aborted a plan',
  verified: 'verified the run',
  verification_failed: 'found the run not verified',
  estop: 'pressed E-STOP',
  estop_released: 'released the e-stop',
  calibration_run_previewed: 'planned a calibration run',
  calibration_run_done: 'finished the calibration run',
  calibration_run_failed: 'found the calibration run not good enough',
  arm_disconnected: "lost the arm's driver",
  arm_reconnected: "reconnected to the arm's driver",
};
const words = (key) => AUDIT_WORDS[key] || String(key).replace(/_/g, ' ');

/** An audit entry's detail in words: JSON becomes "name value" pairs, flags become words. */
function detailWords(detail) {
  const text = String(detail ?? '');
  if (/^[[{]/.test(text)) {
    try {
      const v = JSON.parse(text);
      if (v && typeof v === 'object' && !Array.isArray(v)) {
        return Object.entries(v).filter(([, x]) => x !== null && typeof x !== 'object')
          .map(([k, x]) => `${k.replace(/_/g, ' ')}: ${typeof x === 'number' ? fmt(x, Number.isInteger(x) ? 0 : 2) : x === true ? 'yes' : x === false ? 'no' : x}`)
          .join('; ');
      }
    } catch {
      // Not JSON after all: shown as it is.
    }
  }
  return text.replace(/\bok=true\b/, 'passes validation').replace(/\bok=false\b/, 'refused by validation').replace(/\+-/g, '±');
}

/** The recordings kept: each with its downloads (a recovery's bundle and MCAP, an execution's MCAP). */
async function loadRecordings() {
  const r = await api('GET', '/api/recordings');
  const what = (x) => x.kind === 'recovery' ? `recovery ${x.id}` : `${x.execution?.plan_kind === 'task' ? 'task' : (x.execution?.plan_kind || 'execution')} ${x.id}${x.execution ? `, ${fmt(x.execution.ended_unix - x.execution.started_unix, 0)} s` : ''}`;
  $('#recording-rows').replaceChildren(...r.recordings.map((x) => el('tr', { dataset: { recording: x.id } },
    el('td', { class: 'mono' }, new Date(x.created_unix * 1000).toLocaleTimeString()),
    el('td', {}, what(x)),
    el('td', { class: 'mono' }, `${fmt(x.bytes / 1e6, 1)} MB`),
    el('td', {}, ...x.formats.map((f) => el('a', { class: 'download', href: `/api/recordings/${encodeURIComponent(x.id)}?format=${f}`, download: `${x.id}.${f === 'mcap' ? 'mcap' : 'tar'}` }, f === 'mcap' ? 'MCAP' : 'bundle (tar)'))))));
}

async function loadAudit() {
  try {
    loadRecordings().catch(() => {});
    const r = await api('GET', '/api/audit');
    $('#audit-rows').replaceChildren(...r.entries.slice(0, 200).map((e) => el('tr', { dataset: { action: e.action } },
      el('td', { class: 'mono' }, new Date(e.t_unix * 1000).toLocaleTimeString()),
      el('td', {}, `${e.user} (${e.role})`), el('td', {}, words(e.action)),
      el('td', {}, detailWords(e.detail) + (e.plan_hash ? ` · plan hash ${e.plan_hash.slice(0, 12)}` : '')))));
  } catch (e) {
    if (e instanceof ApiError && e.status === 401) showLogin('Your session ended: log in again.');
  }
}

// ---------- start ----------
window.addEventListener('error', (e) => window.vlink.stats.errors.push(String(e.message)));
(async () => {
  let me = null;
  try {
    me = await api('GET', '/api/session');
  } catch (e) {
    return showLogin(`The server did not answer: ${e.message}`);
  }
  if (me.user) await startConsole(me);
  else showLogin();
})();
