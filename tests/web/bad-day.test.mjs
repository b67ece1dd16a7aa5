// The console on a bad day, at a tablet's two sizes and a phone's: a refused plan says so in
// the steps too; messages never cover a button; an empty field is named, not taken for 0; the
// login page's E-STOP says what to do; the heat map's reason shows where the eye is; the roll is
// drawn unwrapped; a frozen server is seen (the camera's age counts, the link says "no word");
// a restarted server is announced with what was dropped. Screenshots of each viewport go to
// test-artifacts/web/vp-*.png.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { apiAs, openAs, phase, shot, useCell, waitPhase } from './harness.mjs';

const cell = useCell();
const VIEWPORTS = [['landscape', { width: 1180, height: 820 }], ['portrait', { width: 820, height: 1180 }], ['phone', { width: 390, height: 844 }]];
const ok = (r, what) => assert.ok(r.status >= 200 && r.status < 300, `${what}: ${r.status} ${JSON.stringify(r.body)}`);


/** The toast's box and every visible button it overlaps (none, or the test fails). */
async function toastOverButtons(page) {
  return page.evaluate(() => {
    const t = document.querySelector('#toast');
    if (!t || t.hidden) return { shown: false, over: [] };
    const r = t.getBoundingClientRect();
    const over = [...document.querySelectorAll('button')].filter((b) => b.offsetParent !== null || getComputedStyle(b).position === 'fixed')
      .filter((b) => {
        const q = b.getBoundingClientRect();
        return q.width > 0 && q.left < r.right && r.left < q.right && q.top < r.bottom && r.top < q.bottom;
      })
      .map((b) => b.id || b.textContent.trim());
    return { shown: true, over, box: r.toJSON() };
  });
}

test('the login page\'s E-STOP says it was not sent and what to do instead', async () => {
  const context = await cell.browser.newContext({ viewport: { width: 390, height: 844 }, hasTouch: true });
  const page = await context.newPage();
  await page.goto(cell.server.url);
  await page.waitForSelector('#login:not([hidden])');
  await page.tap('#estop');
  const said = await page.textContent('#login-error');
  assert.match(said, /E-STOP NOT SENT: log in first.*hardware stop/);
  assert.doesNotMatch(said, /POST|\/api/, 'the API speaks to a technician');
  await shot(page, 'vp-phone-login-estop');
  await context.close();
});

test('a refused plan, at every size: refused in the steps, messages over no button, screenshots', async () => {
  const { url } = cell.server;
  const tech = await apiAs(url, 'tech');
  const train = await apiAs(url, 'train');
  // The paper's Fig. 6 case: joint 3 locked at 50 deg, A to C, which the locked arm cannot reach.
  const scenarios = (await tech.call('GET', '/api/scenarios')).body;
  const fig6 = scenarios.scenarios.find((s) => s.id === 'fig6');
  ok(await tech.call('POST', '/api/calibration/hand-eye'), 'calibrate');
  ok(await train.call('POST', '/api/faults', fig6.fault), 'stage');
  await waitPhase(tech, ['fault_suspected']);
  for (const [path, body] of [['/api/fault/confirm', { joint: 3 }], ['/api/calibration/hand-eye'], ['/api/recovery'], ['/api/recovery/accept']]) ok(await tech.call('POST', path, body), path);
  const planRefused = async () => {
    const p = await tech.call('POST', '/api/plans', { ...fig6.task, speed_scale: 0.1 });
    assert.equal(p.status, 201, JSON.stringify(p.body));
    assert.equal(p.body.ok, false, 'the paper case validated');
    return p.body;
  };
  let plan = await planRefused();

  for (const [name, viewport] of VIEWPORTS) {
    const page = await openAs(cell.browser, url, 'tech', viewport);
    await page.waitForFunction((id) => window.vlink.S.plan?.id === id && window.vlink.scene?.robot, plan.id);
    await page.waitForFunction(() => document.querySelector('.steps li.now')?.textContent === 'Plan refused', null, { timeout: 3000 });
    assert.equal(await page.textContent('#phase'), 'Plan refused');
    assert.equal(await page.$$eval('.steps li', (li) => li.filter((l) => l.textContent === 'Plan previewed').length), 0, 'the steps still say "Plan previewed"');
    assert.match(await page.textContent('#plan-heading'), /refused/);
    // The 3D view holds the arm and the plan's ghost at this size too.
    const out = await page.evaluate(() => {
      const sc = window.vlink.scene;
      return [sc.robot, sc.ghost].flatMap((r) => sc.armCorners(r).map((c) => sc.project(c))).filter((p) => !p.inside);
    });
    assert.deepEqual(out, [], `${name}: the arm or the ghost leaves the 3D view`);
    assert.equal(await page.evaluate(() => window.vlink.scene.ghost.visible), true, `${name}: no ghost for a previewed plan`);
    await shot(page, `vp-${name}-plan-refused`);
    // The e-stop's message and the release's: over the header's words, never over a button.
    await page.tap('#estop');
    await page.waitForFunction(() => /E-stop: the arm is stopped/.test(document.querySelector('#toast')?.textContent || ''));
    await page.waitForSelector('#do-release');
    const a = await toastOverButtons(page);
    assert.ok(a.shown);
    assert.deepEqual(a.over, [], `${name}: the toast ${JSON.stringify(a.box)} covers ${a.over}`);
    await shot(page, `vp-${name}-estopped-toast`);
    await page.locator('#do-release').scrollIntoViewIfNeeded();
    await page.tap('#do-release');
    await page.waitForFunction(() => /E-stop released/.test(document.querySelector('#toast')?.textContent || ''));
    const b = await toastOverButtons(page);
    assert.deepEqual(b.over, [], `${name}: the toast ${JSON.stringify(b.box)} covers ${b.over}`);
    assert.deepEqual(page.errors, [], `${name}: console errors`);
    await page.context().close();
    plan = await planRefused();
  }
});

test('an empty angle is named and nothing is sent; the heat map\'s reason shows where the eye is; the roll is unwrapped', async () => {
  const { url } = cell.server;
  const tech = await apiAs(url, 'tech');
  const trainer = await openAs(cell.browser, url, 'train', { width: 820, height: 1180 });
  await trainer.click('[data-tab=trainer]');
  const staged = async () => (await tech.call('GET', '/api/audit')).body.entries.filter((e) => e.action === 'fault_staged').length;
  const before = await staged();
  await trainer.fill('#fault-angle', '');
  await trainer.click('#fault-form button[type=submit]');
  await trainer.waitForSelector('#fault-form .refusal');
  assert.match(await trainer.textContent('#fault-form .refusal'), /The angle is empty: enter a number/);
  assert.doesNotMatch(await trainer.textContent('#fault-form .refusal'), /0\.000/);
  assert.equal(await staged(), before, 'an empty field was sent as 0');

  // The sweep: tap a cell of the last row; its reason is on screen, inside the tab's view.
  await trainer.click('#sweep-run');
  await trainer.waitForSelector('.heat td.fail', { timeout: 60000 });
  const last = trainer.locator('.heat tbody tr:last-child td').last();
  await last.scrollIntoViewIfNeeded();
  await last.tap();
  await trainer.waitForFunction(() => /^Joint \d at/.test(document.querySelector('.sweep-detail').textContent));
  const seen = await trainer.evaluate(() => {
    const d = document.querySelector('.sweep-detail').getBoundingClientRect();
    const t = document.querySelector('.tab[data-tab="trainer"]').getBoundingClientRect();
    return { d: d.toJSON(), t: t.toJSON(), h: innerHeight };
  });
  assert.ok(seen.d.top >= seen.t.top - 1 && seen.d.bottom <= Math.min(seen.t.bottom, seen.h) + 1, `the reason is out of view: ${JSON.stringify(seen)}`);
  await shot(trainer, 'vp-portrait-sweep-reason');

  // Fig. 9: the tool's roll along the plan, drawn without a jump at +-180 deg.
  const page = await openAs(cell.browser, url, 'tech', { width: 1180, height: 820 });
  await page.waitForFunction(() => window.vlink.S.plan?.plans?.adapted?.waypoints?.length > 2);
  await page.click('[data-tab=plan]');
  await page.waitForFunction(() => document.querySelector('#chart-rpy').__chart);
  const r = await page.evaluate(() => {
    const wps = window.vlink.S.plan.plans.adapted.waypoints;
    const raw = wps.map((w) => w.tool_rpy_deg[0]);
    const drawn = document.querySelector('#chart-rpy').__chart.data[1];
    const jump = (xs) => Math.max(...xs.slice(1).map((x, i) => Math.abs(x - xs[i])));
    return { raw: jump(raw), drawn: jump(drawn), n: drawn.length, m: wps.length, rawStart: raw[0], drawnStart: drawn[0] };
  });
  assert.ok(r.raw > 300, `the plan's roll does not wrap (largest step ${r.raw}): this test needs one that does`);
  assert.ok(r.drawn < 30, `the drawn roll jumps by ${r.drawn} deg`);
  assert.equal(r.n, r.m);
  assert.ok(Math.abs(r.drawnStart - r.rawStart) < 1e-9, 'the drawn roll starts on another turn than the plan');
  await shot(page, 'vp-landscape-rpy-unwrapped');
  assert.deepEqual(trainer.errors, []);
  assert.deepEqual(page.errors, []);
  await trainer.context().close();
  await page.context().close();
});

test('a frozen server is seen (the picture\'s age counts, the link says no word); a restarted one is announced', async () => {
  const { url } = cell.server;
  const page = await openAs(cell.browser, url, 'tech', { width: 390, height: 844 });
  await page.waitForFunction(() => window.vlink.camera?.stats.drawn > 5 && window.vlink.S.state);
  const was = await page.evaluate(() => window.vlink.S.state.workflow);
  assert.notEqual(was.phase, 'normal', 'the restart below needs a fault to drop');
  // Frozen (SIGSTOP): the sockets stay open and nothing arrives.
  process.kill(cell.server.child.pid, 'SIGSTOP');
  try {
    await page.waitForFunction(() => document.querySelector('#cam-fps').dataset.stale === 'true', null, { timeout: 5000 });
    await page.waitForFunction(() => /No word from the server for \d+ s/.test(document.querySelector('#banner').textContent) && !document.querySelector('#banner').hidden, null, { timeout: 5000 });
    await page.waitForTimeout(1200);
    const label = await page.textContent('#cam-fps');
    const secs = Number(label.match(/no new frame for (\d+) s/)?.[1]);
    assert.ok(secs >= 2, `the camera's age does not count: "${label}"`);
    assert.equal(await page.textContent('#link'), 'no word');
    await shot(page, 'vp-phone-server-frozen');
  } finally {
    process.kill(cell.server.child.pid, 'SIGCONT');
  }
  await page.waitForFunction(() => document.querySelector('#cam-fps').dataset.stale === 'false' && document.querySelector('#banner').hidden, null, { timeout: 5000 });
  // Killed and started again: the page says what was dropped.
  await cell.server.restart();
  await page.waitForSelector('#restart-notice:not([hidden])', { timeout: 20000 });
  const notice = await page.textContent('#restart-notice');
  assert.match(notice, /The server restarted at/);
  assert.match(notice, new RegExp(`the fault on joint ${was.confirmed_joint}`));
  if (was.current_plan) assert.ok(notice.includes(was.current_plan), notice);
  await phase(page, 'normal');
  await shot(page, 'vp-phone-server-restarted');
  await page.tap('#restart-ok');
  assert.equal(await page.isVisible('#restart-notice'), false);
  // Chromium's own lines for the sockets of a killed server are expected; nothing else.
  assert.deepEqual(page.errors.filter((e) => !/net::ERR_CONNECTION_(RESET|REFUSED)/.test(e)), []);
  await page.context().close();
});
