// The arm's driver lost (issue: the arm link): while the state document says
// `link.connected === false`, the console says ARM DISCONNECTED in its header and #link-lost on
// the card, and offers no button on the way to moving the arm (plan, approve, execute, the
// calibration run); when the driver is back they are drawn again. A hold on "approve" that the
// loss interrupts approves nothing, even when the finger stays down past the hold's time.
//
// The simulated cell's arm is in the server's process and its link is always up (cell/sim.rs:
// `Link::up(1)`, no trainer endpoint drops it; the ROS cell's suite, tests/ros, drops a real
// driver). So this test takes the page's /ws/state stream through Playwright's WebSocket route,
// passes every message of the real server on, and, while `down` is set, rewrites the document's
// `link` as the server words a lost driver. The server itself keeps its link: what is tested here
// is the page, not the server's refusals (those are in the server's and the ROS cell's tests).
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { apiAs, fingerHold, openAs, phase, rewriteStateStream, shot, useCell, waitPhase } from './harness.mjs';

const cell = useCell();
const ok = (r, what) => assert.ok(r.status >= 200 && r.status < 300, `${what}: ${r.status} ${JSON.stringify(r.body)}`);

/** Every button that leads to the arm moving, by its id. */
const MOVING = ['#do-calibration-run', '#do-approve', '#do-execute', '#do-plan', '#do-plan-offer', '#do-plan-ab'];
const REASON = 'no joint state for 0.3 s';

/**
 * A technician's page whose state stream passes through the test: `page.link.drop()` and
 * `page.link.restore()` switch the arm's link in every document that follows.
 */
async function openWithLink(browser, url, viewport) {
  const page = await openAs(browser, url, 'tech', viewport);
  const link = { down: false };
  await rewriteStateStream(page, (doc) => (link.down
    ? { ...doc, link: { connected: false, epoch: doc.link?.epoch ?? 1, reason: REASON } }
    : null));
  await page.waitForFunction(() => window.vlink.S.state?.link?.connected === true && window.vlink.scene?.robot);
  page.link = {
    async drop() {
      link.down = true;
      await page.waitForSelector('#link-lost');
      await page.waitForFunction(() => /ARM DISCONNECTED/.test(document.querySelector('#phase').textContent));
    },
    async restore() {
      link.down = false;
      await page.waitForSelector('#link-lost', { state: 'detached' });
      await page.waitForFunction(() => !/ARM DISCONNECTED/.test(document.querySelector('#phase').textContent));
    },
  };
  return page;
}

/** The arm-moving buttons on the page now (their selectors). */
async function movingButtons(page) {
  return page.evaluate((sels) => sels.filter((s) => document.querySelector(s)), MOVING);
}

async function expectLinkDownCard(page, what) {
  assert.match(await page.textContent('#phase'), /ARM DISCONNECTED/, what);
  const said = await page.textContent('#link-lost');
  assert.match(said, new RegExp(`disconnected \\(${REASON}\\)`), what);
  assert.match(said, /their buttons come back with the driver/, what);
  assert.deepEqual(await movingButtons(page), [], `${what}: a button that moves the arm while its driver is lost`);
}

/** Holds the mouse on `selector` from now until `release()` is called. */
async function pressOn(page, selector) {
  await page.locator(selector).scrollIntoViewIfNeeded();
  const box = await page.locator(selector).boundingBox();
  await page.mouse.move(box.x + box.width / 2, box.y + box.height / 2);
  await page.mouse.down();
  return { release: () => page.mouse.up() };
}

test('the arm link lost: ARM DISCONNECTED, #link-lost, no arm-moving button, a hold cut short approves nothing; all back with the link', async () => {
  const { url } = cell.server;
  const tech = await apiAs(url, 'tech');
  const train = await apiAs(url, 'train');
  ok(await tech.call('POST', '/api/calibration/hand-eye'), 'calibrate');

  // Normal: the calibration run's button goes and comes back with the link.
  const page = await openWithLink(cell.browser, url, { width: 1024, height: 768 });
  await phase(page, 'normal');
  await page.waitForSelector('#do-calibration-run');
  await page.link.drop();
  await expectLinkDownCard(page, 'normal');
  await shot(page, 'arm-link-lost-normal');
  await page.link.restore();
  await page.waitForSelector('#do-calibration-run');

  // A plan previewed (joint 4 locked at 200 deg, A to C validates): approve and the plan form go.
  ok(await train.call('POST', '/api/faults', { joint: 4, kind: 'locked', angle_deg: 200 }), 'stage');
  await waitPhase(tech, ['fault_suspected']);
  for (const [path, body] of [['/api/fault/confirm', { joint: 4 }], ['/api/calibration/hand-eye'], ['/api/recovery'], ['/api/recovery/accept']]) {
    ok(await tech.call('POST', path, body), path);
  }
  await phase(page, 'angle_accepted');
  await page.waitForSelector('#do-plan');
  await page.link.drop();
  await expectLinkDownCard(page, 'angle accepted');
  await page.link.restore();
  const planned = await tech.call('POST', '/api/plans', { task: 'pick_and_place', pick_m: [0.16, -0.25, 0.02], place_m: [-0.16, -0.5, 0.03], speed_scale: 1.0 });
  assert.equal(planned.status, 201, JSON.stringify(planned.body));
  assert.equal(planned.body.ok, true);
  await phase(page, 'plan_previewed');
  await page.waitForSelector('#do-approve');
  await page.link.drop();
  await expectLinkDownCard(page, 'plan previewed');
  assert.match(await page.textContent('#action'), new RegExp(`${planned.body.id} previewed`), 'the plan itself is still shown');
  await shot(page, 'arm-link-lost-plan-previewed');
  await page.link.restore();
  await page.waitForSelector('#do-approve');

  // A hold on approve that the loss interrupts: the card is drawn again under the mouse, which
  // stays down past the hold's 1.5 s, on the link's return too. Nothing is approved.
  const hold = await pressOn(page, '#do-approve');
  await page.waitForFunction(() => document.querySelector('#do-approve')?.classList.contains('holding'));
  await page.link.drop();
  await page.link.restore();
  await page.waitForSelector('#do-approve');
  await page.waitForTimeout(2000);
  await hold.release();
  await page.waitForTimeout(500);
  assert.equal(await tech.phase(), 'plan_previewed', 'a hold cut short by the lost link approved the plan');
  const audit = (await tech.call('GET', '/api/audit')).body.entries.map((e) => e.action);
  assert.ok(!audit.includes('plan_approved'), audit.slice(0, 5).join(' '));

  // Approved (a finger's full hold): Execute goes with the link, Withdraw stays.
  await fingerHold(page, '#do-approve', 2500);
  await phase(page, 'approved');
  await page.waitForSelector('#do-execute');
  await page.link.drop();
  await expectLinkDownCard(page, 'approved');
  assert.equal(await page.isVisible('#do-withdraw'), true, 'an approval cannot be withdrawn while the link is lost');
  await shot(page, 'arm-link-lost-approved');
  await page.link.restore();
  await page.waitForSelector('#do-execute');
  assert.equal(await tech.phase(), 'approved');
  assert.deepEqual(page.errors, [], 'console errors');
  ok(await tech.call('POST', `/api/plans/${planned.body.id}/withdraw`), 'withdraw');
  await page.context().close();
});

test('on a phone, the lost link\'s card fits and keeps the E-STOP on screen', async () => {
  const { url } = cell.server;
  const page = await openWithLink(cell.browser, url, { width: 390, height: 844 });
  await phase(page, 'plan_previewed');
  await page.waitForSelector('#do-approve');
  await page.link.drop();
  await expectLinkDownCard(page, 'phone');
  const m = await page.evaluate(() => {
    const r = document.querySelector('#estop').getBoundingClientRect();
    document.querySelector('#link-lost').scrollIntoView({ block: 'center' });
    const e = document.querySelector('#estop').getBoundingClientRect();
    return { scrollW: document.documentElement.scrollWidth, W: innerWidth, H: innerHeight, estop: [r.top, r.bottom, e.top, e.bottom] };
  });
  assert.ok(m.scrollW <= m.W + 1, `the page is ${m.scrollW} px wide on a ${m.W} px screen`);
  assert.ok(m.estop.every((y) => y >= 0 && y <= m.H), `the E-STOP leaves the screen: ${m.estop}`);
  await shot(page, 'arm-link-lost-phone');
  await page.link.restore();
  await page.waitForSelector('#do-approve');
  assert.deepEqual(page.errors, [], 'console errors');
  await page.context().close();
});
