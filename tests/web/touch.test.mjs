// Approve and execute are two acts, with a real finger: touch events sent through Chromium's
// DevTools protocol (Input.dispatchTouchEvent), at a tablet's landscape and portrait sizes and a
// phone's. A 2.5 s hold on "approve" approves the plan and starts nothing, whatever the page
// draws under the finger when the hold completes; Execute takes its own fresh press, away from
// where the approve button was; an approval can be withdrawn.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { apiAs, openAs, phase, shot, useCell, waitPhase } from './harness.mjs';

const cell = useCell();


const PLAN = { task: 'pick_and_place', pick_m: [0.16, -0.25, 0.02], place_m: [-0.16, -0.5, 0.03], speed_scale: 1.0 };

/** Holds a finger on `selector`'s centre for `ms`, as a person would (touch start, wait, end). */
async function fingerHold(page, selector, ms) {
  // The card may be drawn again as the page loads the plan: find the button once it stays put.
  let box = null;
  for (let i = 0; !box; i++) {
    try {
      await page.locator(selector).scrollIntoViewIfNeeded({ timeout: 2000 });
      box = await page.locator(selector).boundingBox();
    } catch (e) {
      if (i >= 5) throw e;
    }
    if (!box) await page.waitForTimeout(200);
  }
  const x = box.x + box.width / 2;
  const y = box.y + box.height / 2;
  const cdp = await page.context().newCDPSession(page);
  await cdp.send('Input.dispatchTouchEvent', { type: 'touchStart', touchPoints: [{ x, y, id: 1 }] });
  await page.waitForTimeout(ms);
  await cdp.send('Input.dispatchTouchEvent', { type: 'touchEnd', touchPoints: [] });
  await cdp.detach();
  return box;
}

const overlap = (a, b) => a.x < b.x + b.width && b.x < a.x + a.width && a.y < b.y + b.height && b.y < a.y + a.height;

test('a 2.5 s finger hold on approve approves and starts nothing; execute needs its own press', async () => {
  const tech = await apiAs(cell.server.url, 'tech');
  const train = await apiAs(cell.server.url, 'train');
  // To a plan that validates: calibrate, joint 4 locked at 200 deg, recover, accept, plan.
  assert.equal((await tech.call('POST', '/api/calibration/hand-eye')).status, 200);
  assert.equal((await train.call('POST', '/api/faults', { joint: 4, kind: 'locked', angle_deg: 200 })).status, 200);
  await waitPhase(tech, ['fault_suspected']);
  for (const [path, body] of [['/api/fault/confirm', { joint: 4 }], ['/api/calibration/hand-eye'], ['/api/recovery'], ['/api/recovery/accept']]) {
    const r = await tech.call('POST', path, body);
    assert.equal(r.status, 200, `${path}: ${JSON.stringify(r.body)}`);
  }
  const planned = await tech.call('POST', '/api/plans', PLAN);
  assert.equal(planned.status, 201, JSON.stringify(planned.body));
  assert.equal(planned.body.ok, true);
  const id = planned.body.id;

  for (const [name, viewport] of [['landscape', { width: 1180, height: 820 }], ['portrait', { width: 820, height: 1180 }], ['phone', { width: 390, height: 844 }]]) {
    const page = await openAs(cell.browser, cell.server.url, 'tech', viewport);
    await phase(page, 'plan_previewed');
    await page.waitForFunction(() => window.vlink.S.plan?.id === window.vlink.S.state.workflow.current_plan);
    await page.waitForSelector('#do-approve');
    // A short touch approves nothing.
    await fingerHold(page, '#do-approve', 400);
    await page.waitForTimeout(800);
    assert.equal(await tech.phase(), 'plan_previewed', `${name}: a 0.4 s touch approved`);
    // 2.5 s: approved, and nothing else.
    const approveBox = await fingerHold(page, '#do-approve', 2500);
    await phase(page, 'approved');
    await page.waitForTimeout(1500);
    assert.equal(await tech.phase(), 'approved', `${name}: the finger's release did more than approve`);
    const audit = (await tech.call('GET', '/api/audit')).body.entries.map((e) => e.action);
    assert.equal(audit[0], 'plan_approved', `${name}: ${audit.slice(0, 3)}`);
    assert.ok(!audit.includes('plan_executing'), `${name}: executing after a hold`);
    // Execute is drawn away from where the approve button was.
    await page.waitForSelector('#do-execute');
    const executeBox = await page.locator('#do-execute').boundingBox();
    assert.ok(!overlap(approveBox, executeBox), `${name}: Execute ${JSON.stringify(executeBox)} under the approve button ${JSON.stringify(approveBox)}`);
    await shot(page, `touch-${name}-approved`);
    // A release alone on Execute (a finger that went down elsewhere) does nothing: a click event
    // without its own press.
    await page.waitForTimeout(700);
    await page.evaluate(() => document.querySelector('#do-execute').click());
    await page.waitForTimeout(500);
    assert.equal(await tech.phase(), 'approved', `${name}: a bare click executed`);
    if (name !== 'phone') {
      // Withdraw, and the next size starts from the preview again.
      const w = await tech.call('POST', `/api/plans/${id}/withdraw`);
      assert.equal(w.status, 200, JSON.stringify(w.body));
      await page.context().close();
      continue;
    }
    // On the phone: a fresh tap of its own on Execute runs the plan.
    await fingerHold(page, '#do-execute', 120);
    await phase(page, 'executing');
    await shot(page, 'touch-phone-executing');
    await waitPhase(tech, ['verified', 'aborted'], 60000);
    await page.context().close();
  }
  const audit = (await tech.call('GET', '/api/audit')).body.entries.map((e) => e.action);
  assert.equal(audit.filter((a) => a === 'plan_approval_withdrawn').length, 2, audit.join(' '));
  assert.equal(audit.filter((a) => a === 'plan_executing').length, 1, audit.join(' '));
});
