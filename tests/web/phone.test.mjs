// The console on a phone (issue 10, finding 2): at 390x844 and 360x740, one column with no
// horizontal scroll, the E-STOP inside the screen wherever the page is scrolled, and every
// visible control at least 44 px and reachable (scrolled to, it is what a tap at its centre hits,
// not the E-STOP or a neighbour), for the technician and the trainer, before and after a fault.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { PASSWORD, layoutProblems, openAs, phase, shot, useCell } from './harness.mjs';

const cell = useCell();

async function check(page, what) {
  const { problems, controls } = await layoutProblems(page);
  assert.ok(controls >= 3, `${what}: only ${controls} controls seen: the test tests nothing`);
  assert.deepEqual(problems, [], what);
}

test('on a phone: one column, no horizontal scroll, the E-STOP on screen, every control reachable', async () => {
  const r = await fetch(`${cell.server.url}/api/session`, {
    method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify({ user: 'train', password: PASSWORD }),
  });
  const { token } = await r.json();
  for (const viewport of [{ width: 390, height: 844 }, { width: 360, height: 740 }]) {
    const size = `${viewport.width}x${viewport.height}`;
    const tech = await openAs(cell.browser, cell.server.url, 'tech', viewport);
    await phase(tech, 'normal');
    await tech.waitForSelector('#do-calibration-run');
    await check(tech, `${size} technician, normal`);
    const grid = await tech.evaluate(() => getComputedStyle(document.querySelector('.grid')).gridTemplateColumns.split(' ').length);
    assert.equal(grid, 1, `${size}: ${grid} columns`);
    await shot(tech, `phone-${size}-normal`);
    for (const tab of ['joints', 'plan', 'audit']) {
      await tech.click(`[data-tab=${tab}]`);
      await check(tech, `${size} technician, ${tab} tab`);
    }
    await tech.click('[data-tab=workflow]');
    const trainer = await openAs(cell.browser, cell.server.url, 'train', viewport);
    await trainer.click('[data-tab=trainer]');
    await trainer.waitForSelector('[data-scenario=fig6]');
    await check(trainer, `${size} trainer, scenarios`);
    await shot(trainer, `phone-${size}-trainer`);
    // A fault: the technician's confirm buttons.
    const staged = await fetch(`${cell.server.url}/api/faults`, {
      method: 'POST', headers: { Authorization: `Bearer ${token}`, 'Content-Type': 'application/json' },
      body: JSON.stringify({ joint: 3, kind: 'locked', angle_deg: 50 }),
    });
    assert.equal(staged.status, 200);
    await phase(tech, 'fault_suspected');
    await tech.waitForFunction(() => document.querySelectorAll('#action button').length > 0);
    await check(tech, `${size} technician, fault suspected`);
    await shot(tech, `phone-${size}-fault`);
    const cleared = await fetch(`${cell.server.url}/api/faults`, { method: 'DELETE', headers: { Authorization: `Bearer ${token}` } });
    assert.equal(cleared.status, 200);
    await tech.context().close();
    await trainer.context().close();
  }
});

test('with no calibration, a confirmed joint gets no button that can only be refused, but who can fix it', async () => {
  const login = async (user) => (await (await fetch(`${cell.server.url}/api/session`, {
    method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify({ user, password: PASSWORD }),
  })).json()).token;
  const [tt, tr] = [await login('tech'), await login('train')];
  const call = (token, method, path, body) => fetch(`${cell.server.url}${path}`, {
    method, headers: { Authorization: `Bearer ${token}`, 'Content-Type': 'application/json' }, body: JSON.stringify(body ?? {}),
  });
  assert.equal((await call(tr, 'POST', '/api/faults', { joint: 3, kind: 'locked', angle_deg: 50 })).status, 200);
  const tech = await openAs(cell.browser, cell.server.url, 'tech');
  await phase(tech, 'fault_suspected');
  assert.equal((await call(tt, 'POST', '/api/fault/confirm', { joint: 3 })).status, 200);
  await phase(tech, 'joint_confirmed');
  await tech.waitForSelector('#no-calibration');
  assert.equal(await tech.$('#do-use-calibration'), null, 'a "Use the calibration" button with no calibration to use');
  assert.match(await tech.textContent('#action'), /trainer clears the fault/);
  await shot(tech, 'no-calibration-next-step');
  await tech.context().close();
  assert.equal((await call(tr, 'DELETE', '/api/faults')).status, 200);
});
