// The browser tests' harness: the real `vlink serve` binary on a random port with a fresh data
// directory and three users, and Debian's Chromium driven by playwright-core.
import { spawn, spawnSync } from 'node:child_process';
import { mkdirSync, mkdtempSync, rmSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { dirname, join, resolve } from 'node:path';
import { fileURLToPath } from 'node:url';
import { after, before } from 'node:test';
import { chromium } from '../../web/node_modules/playwright-core/index.mjs';

const root = resolve(dirname(fileURLToPath(import.meta.url)), '../..');
// VLINK_BIN and VLINK_WEB_DIST: another build to test (an older one, to see a test fail before a fix).
export const BIN = process.env.VLINK_BIN || join(root, 'target/release/vlink');
export const ARTIFACTS = join(root, 'test-artifacts/web');
export const PASSWORD = 'correct horse';
export const USERS = { tech: 'technician', view: 'viewer', train: 'trainer' };

/** Starts the server; resolves to {url, stop()}. */
export async function startServer({ timeScale = 10, simLayout = null } = {}) {
  const dataDir = mkdtempSync(join(tmpdir(), 'vlink-web-'));
  for (const [user, role] of Object.entries(USERS)) {
    const r = spawnSync(BIN, ['user', 'add', user, '--role', role, '--data-dir', dataDir], { input: `${PASSWORD}\n` });
    if (r.status !== 0) throw new Error(`vlink user add ${user}: ${r.stderr}`);
  }
  const server = {
    url: null,
    child: null,
    log: '',
    /** kill -9, then the same binary on the same port and data directory. */
    async restart() {
      this.child.kill('SIGKILL');
      await new Promise((ok) => this.child.once('exit', ok));
      await serve(this, new URL(this.url).host);
    },
    stop() {
      this.child.kill('SIGKILL');
      rmSync(dataDir, { recursive: true, force: true });
    },
  };
  const serve = async (s, addr) => {
    const child = spawn(BIN, ['serve', '--addr', addr, '--data-dir', dataDir, '--time-scale', String(timeScale),
      ...(simLayout ? ['--sim-layout', simLayout] : []),
      '--web-dir', process.env.VLINK_WEB_DIST || join(root, 'web/dist')], { stdio: ['ignore', 'pipe', 'pipe'] });
    s.child = child;
    child.stderr.on('data', (d) => (s.log += d));
    s.url = await listening(child, () => s.log);
  };
  await serve(server, '127.0.0.1:0');
  return server;
}

function listening(child, log) {
  return new Promise((ok, fail) => {
    let out = '';
    const timer = setTimeout(() => fail(new Error(`vlink serve did not start in 20 s: ${log()}`)), 20000);
    child.stdout.on('data', (d) => {
      out += d;
      const m = out.match(/vlink serving on (http:\/\/\S+)/);
      if (m) {
        clearTimeout(timer);
        ok(m[1]);
      }
    });
    child.on('exit', (code) => fail(new Error(`vlink serve exited (${code}): ${log()}`)));
  });
}

export async function launch() {
  mkdirSync(ARTIFACTS, { recursive: true });
  return chromium.launch({
    executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
    args: ['--no-sandbox', '--disable-gpu', '--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--disable-quic',
      '--no-first-run', '--disable-background-networking', '--disable-component-update', '--disable-sync'],
  });
}

/** A page logged in as `user`, its console errors collected in `page.errors`. */
export async function openAs(browser, url, user, viewport = { width: 1024, height: 768 }) {
  const context = await browser.newContext({ viewport, hasTouch: true });
  const page = await context.newPage();
  page.errors = [];
  page.refusals = [];
  page.on('console', (m) => {
    if (m.type() !== 'error') return;
    // Chromium's own line for a 4xx answer (the network's, not the page's: a page cannot turn it
    // off) is a refusal the page showed in words, not a fault of the page.
    if (/^Failed to load resource: the server responded with a status of 4\d\d/.test(m.text()) && m.location()?.url?.includes('/api/')) {
      page.refusals.push(`${m.location().url}: ${m.text()}`);
      return;
    }
    page.errors.push(m.text());
  });
  page.on('pageerror', (e) => page.errors.push(e.message));
  await page.goto(url);
  await page.fill('#login-user', user);
  await page.fill('#login-password', PASSWORD);
  await page.click('#login-form button[type=submit]');
  await page.waitForSelector('#console:not([hidden])');
  return page;
}

export async function shot(page, name) {
  await page.screenshot({ path: join(ARTIFACTS, `${name}.png`) });
}

/** Holds a finger on `selector`'s centre for `ms` (touch start, wait, touch end, through DevTools). */
export async function fingerHold(page, selector, ms) {
  const target = page.locator(selector);
  await target.scrollIntoViewIfNeeded();
  const box = await target.boundingBox();
  const cdp = await page.context().newCDPSession(page);
  const touchPoints = [{ x: box.x + box.width / 2, y: box.y + box.height / 2, id: 1 }];
  await cdp.send('Input.dispatchTouchEvent', { type: 'touchStart', touchPoints });
  await page.waitForTimeout(ms);
  await cdp.send('Input.dispatchTouchEvent', { type: 'touchEnd', touchPoints: [] });
  await cdp.detach();
}

/**
 * Passes the page's /ws/state stream through the test: each of the real server's documents goes
 * on as `rewrite(doc)` makes it (null: as it came). Takes the sockets opened after it, so the page
 * is loaded again (its cookie logs it in) and shown before this returns.
 */
export async function rewriteStateStream(page, rewrite) {
  await page.routeWebSocket(/\/ws\/state$/, (ws) => {
    const server = ws.connectToServer();
    server.onMessage((message) => {
      const doc = rewrite(JSON.parse(String(message)));
      ws.send(doc ? JSON.stringify(doc) : message);
    });
  });
  await page.reload();
  await page.waitForSelector('#console:not([hidden])');
}

/** Waits until the page shows the workflow phase `phase` (the server's word, from /ws/state). */
export async function phase(page, want, timeout = 30000) {
  await page.waitForFunction((p) => window.vlink?.S.state?.workflow?.phase === p, want, { timeout });
}

/**
 * A test file's server and browser, started before its tests and stopped after them:
 * `const cell = useCell()`, then `cell.server.url` and `cell.browser` inside the tests.
 */
export function useCell(options = { timeScale: 10 }) {
  const cell = { server: null, browser: null };
  before(async () => {
    cell.server = await startServer(options);
    cell.browser = await launch();
  });
  after(async () => {
    await cell.browser?.close();
    cell.server?.stop();
  });
  return cell;
}

/** The API as `user`, from node (a bearer token): `call(method, path, body)` -> {status, body}. */
export async function apiAs(url, user) {
  const r = await fetch(`${url}/api/session`, {
    method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify({ user, password: PASSWORD }),
  });
  if (r.status !== 200) throw new Error(`login ${user}: ${r.status}`);
  const { token } = await r.json();
  const call = async (method, path, body) => {
    const res = await fetch(`${url}${path}`, {
      method,
      headers: { Authorization: `Bearer ${token}`, 'Content-Type': 'application/json' },
      body: method === 'GET' ? undefined : JSON.stringify(body ?? {}),
    });
    const text = await res.text();
    return { status: res.status, body: text ? JSON.parse(text) : null };
  };
  return { call, phase: async () => (await call('GET', '/api/state')).body.workflow.phase };
}

/** Waits (polling the API as `c` from apiAs) until the workflow is in one of `want`. */
export async function waitPhase(c, want, ms = 30000) {
  const end = Date.now() + ms;
  for (;;) {
    const p = await c.phase();
    if (want.includes(p)) return p;
    if (Date.now() > end) throw new Error(`never reached ${want}: ${p}`);
    await new Promise((done) => setTimeout(done, 50));
  }
}

/**
 * What is wrong with the page as laid out now on a small screen (issue 10, finding 2): the page
 * wider than the screen, a visible control (a button, an input, a select, a summary, a download
 * link) under 44 px, outside the screen or covered where a tap at its centre lands, the E-STOP off
 * the screen with any of them in view or at either end of the page. A list of sentences (empty
 * when all is well) and the number of controls seen.
 */
export async function layoutProblems(page) {
  return page.evaluate(() => {
    const problems = [];
    const W = window.innerWidth;
    const H = window.innerHeight;
    if (document.documentElement.scrollWidth > W + 1) {
      problems.push(`the page is ${document.documentElement.scrollWidth} px wide on a ${W} px screen`);
    }
    const estopInside = () => {
      const r = document.querySelector('#estop').getBoundingClientRect();
      return r.left >= 0 && r.top >= 0 && r.right <= W && r.bottom <= H;
    };
    const visible = (e) => {
      const r = e.getBoundingClientRect();
      const s = getComputedStyle(e);
      return r.width > 0 && r.height > 0 && s.visibility !== 'hidden' && e.closest('[hidden]') === null;
    };
    const controls = [...document.querySelectorAll('#console button, #console input, #console select, #console summary, #console a.download')]
      .filter(visible);
    for (const c of controls) {
      const name = c.id || c.textContent.trim().slice(0, 30) || c.getAttribute('aria-label') || c.tagName;
      c.scrollIntoView({ block: 'center', inline: 'center' });
      const r = c.getBoundingClientRect();
      const small = c.type === 'range' ? r.height < 44 : r.height < 44 || r.width < 44;
      if (small) problems.push(`${name}: ${Math.round(r.width)}x${Math.round(r.height)} px, under 44`);
      if (r.left < 0 || r.right > W + 1) problems.push(`${name}: outside the screen (x ${Math.round(r.left)}..${Math.round(r.right)})`);
      const hit = document.elementFromPoint(r.left + r.width / 2, r.top + r.height / 2);
      if (!hit || !(hit === c || c.contains(hit) || hit.closest('label')?.contains(c))) {
        problems.push(`${name}: a tap at its centre hits ${hit ? hit.id || hit.className || hit.tagName : 'nothing'}`);
      }
      if (!estopInside()) problems.push(`the E-STOP is off the screen with ${name} in view`);
    }
    window.scrollTo(0, document.documentElement.scrollHeight);
    if (!estopInside()) problems.push('the E-STOP is off the screen at the bottom of the page');
    window.scrollTo(0, 0);
    if (!estopInside()) problems.push('the E-STOP is off the screen at the top of the page');
    return { problems, controls: controls.length };
  });
}
