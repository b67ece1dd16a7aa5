// Accessibility (issue 10, finding 10): axe-core (from npm, pinned in web/package.json) scans the
// login page, the technician's console (each tab), the trainer's tab and the phone layout; no
// violation of serious or critical impact may remain.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { readFileSync } from 'node:fs';
import { dirname, join } from 'node:path';
import { fileURLToPath } from 'node:url';
import { openAs, phase, useCell } from './harness.mjs';

const AXE = readFileSync(join(dirname(fileURLToPath(import.meta.url)), '../../web/node_modules/axe-core/axe.min.js'), 'utf8');

const cell = useCell();

/** The serious and critical violations on the page as it is now, one line each. */
async function violations(page) {
  // Evaluated through the DevTools protocol: the page's CSP (scripts from itself only) does not
  // apply to it, and nothing is added to the page's own files.
  await page.evaluate(AXE);
  const found = await page.evaluate(async () => {
    const r = await window.axe.run(document, { resultTypes: ['violations'] });
    return r.violations.map((v) => ({ id: v.id, impact: v.impact, help: v.help, nodes: v.nodes.slice(0, 3).map((n) => n.target.join(' ')) }));
  });
  return found.filter((v) => v.impact === 'serious' || v.impact === 'critical')
    .map((v) => `${v.impact} ${v.id}: ${v.help} (${v.nodes.join('; ')})`);
}

test('no serious or critical accessibility violation on the login, the console, the trainer tab and a phone', async () => {
  const context = await cell.browser.newContext({ viewport: { width: 1024, height: 768 } });
  const login = await context.newPage();
  await login.goto(cell.server.url);
  await login.waitForSelector('#login:not([hidden])');
  assert.deepEqual(await violations(login), [], 'the login page');
  await context.close();

  const tech = await openAs(cell.browser, cell.server.url, 'tech');
  await phase(tech, 'normal');
  await tech.waitForSelector('#do-calibration-run');
  // The e-stop's accessible name contains what it says on it.
  const name = await tech.getAttribute('#estop', 'aria-label');
  assert.ok(name === null || name.includes(await tech.textContent('#estop')), name);
  for (const tab of ['workflow', 'joints', 'plan', 'audit']) {
    await tech.click(`[data-tab=${tab}]`);
    await tech.waitForTimeout(200);
    assert.deepEqual(await violations(tech), [], `the technician's ${tab} tab`);
  }
  const trainer = await openAs(cell.browser, cell.server.url, 'train');
  await trainer.click('[data-tab=trainer]');
  await trainer.waitForSelector('[data-scenario=fig6]');
  assert.deepEqual(await violations(trainer), [], 'the trainer tab');
  const phone = await openAs(cell.browser, cell.server.url, 'tech', { width: 390, height: 844 });
  await phase(phone, 'normal');
  assert.deepEqual(await violations(phone), [], 'the phone layout');
});
