// The web console in a real browser (Debian's Chromium, headless, through playwright-core)
// against the real `vlink serve` binary. Screenshots of each step go to test-artifacts/web/.
import { after, before, test } from 'node:test';
import assert from 'node:assert/strict';
import { PASSWORD, launch, openAs, phase, shot, startServer } from './harness.mjs';

let server;
let browser;
let tech;
let trainer;
let viewer;

before(async () => {
  server = await startServer({ timeScale: 10 });
  browser = await launch();
});

after(async () => {
  await browser?.close();
  server?.stop();
});

/** Pixels of the 3D canvas that are the arm's dark body (not background, not grid). */
async function armPixels(page) {
  return page.evaluate(() => {
    const c = window.vlink.scene.snapshot();
    const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
    let n = 0;
    for (let i = 0; i < d.length; i += 4) if (d[i] < 150 && d[i + 1] < 150 && d[i + 2] < 170) n += 1;
    return { n, total: c.width * c.height };
  });
}

/** A fingerprint of the camera canvas's pixels (drawn by the page's camera worker). */
async function cameraHash(page) {
  return page.evaluate(() => window.vlink.camera.hash());
}

const stateOf = (page) => page.evaluate(() => window.vlink.S.state);

test('the page loads, logs in and shows no console errors', async () => {
  tech = await openAs(browser, server.url, 'tech');
  await tech.waitForFunction(() => window.vlink.camera?.stats.drawn > 0 && window.vlink.scene?.robot);
  await tech.waitForTimeout(500);
  assert.deepEqual(tech.errors, [], 'console errors on load');
  assert.equal(await tech.textContent('#who'), 'tech · technician');
  assert.equal(await tech.isVisible('#estop'), true);
  await shot(tech, '01-loaded');
});

test('a wrong password is refused with the reason, and nothing logs in', async () => {
  const context = await browser.newContext();
  const page = await context.newPage();
  await page.goto(server.url);
  await page.fill('#login-user', 'tech');
  await page.fill('#login-password', 'not the password');
  await page.click('#login-form button[type=submit]');
  await page.waitForFunction(() => document.querySelector('#login-error').textContent.length > 0);
  assert.match(await page.textContent('#login-error'), /wrong password/);
  assert.equal(await page.isHidden('#console'), true);
  await context.close();
});

test('the 3D canvas draws the arm, and the arm follows the joints', async () => {
  const { n, total } = await armPixels(tech);
  // The arm's body covers a few percent of the view; an empty scene has none of these pixels.
  assert.ok(n > total * 0.01, `only ${n} of ${total} pixels look like the arm`);
  assert.ok(n < total * 0.5, `${n} of ${total} pixels dark: the view is not a picture of the arm`);
  // The drawn arm is the reported one: joint 2 of the loaded model carries the reading.
  const q2 = await tech.evaluate(() => window.vlink.scene.joints(window.vlink.scene.robot)[1].angle);
  const reported = (await stateOf(tech)).joints.q_measured_deg[1];
  assert.ok(Math.abs((q2 * 180) / Math.PI - reported) < 0.5, `model joint 2 ${q2} rad vs reading ${reported} deg`);
});

test('camera frames arrive and change', async () => {
  // Frames arriving, not their rate (docs/BENCHMARKS.md has that): five more drawn, waited for.
  const s0 = await tech.evaluate(() => ({ ...window.vlink.camera.stats }));
  const h0 = await cameraHash(tech);
  await tech.waitForFunction((d) => window.vlink.camera.stats.drawn >= d + 5, s0.drawn, { timeout: 15000 });
  const s1 = await tech.evaluate(() => ({ ...window.vlink.camera.stats }));
  const h1 = await cameraHash(tech);
  assert.ok(s1.drawn >= s0.drawn + 5, `frames drawn ${s0.drawn} -> ${s1.drawn}`);
  assert.ok(s1.lastSeq > s0.lastSeq, `frame seq ${s0.lastSeq} -> ${s1.lastSeq}`);
  assert.notEqual(h0, h1, 'the picture did not change');
  assert.match(await tech.textContent('#cam-fps'), /\d+ fps/);
  assert.equal(await tech.evaluate(() => window.vlink.camera.mode), 'worker', 'Chromium draws the feed in a worker');
  // The fallback for browsers without OffscreenCanvas: the feed drawn on the page.
  const page = await openAs(browser, `${server.url}/?camera=page`, 'view');
  await page.waitForFunction(() => window.vlink.camera?.stats.drawn > 0);
  assert.equal(await page.evaluate(() => window.vlink.camera.mode), 'page', await page.evaluate(() => location.href));
  const p0 = await cameraHash(page);
  const d0 = await page.evaluate(() => window.vlink.camera.stats.drawn);
  // (a loaded machine once drew 4 in the second this waited; it is the drawing that counts)
  await page.waitForFunction((d) => window.vlink.camera.stats.drawn >= d + 5, d0, { timeout: 15000 });
  assert.notEqual(await cameraHash(page), p0, 'the picture did not change on the page');
  assert.deepEqual(page.errors, []);
  await page.context().close();
  // Log out and in again on the same page: the feed comes back (a new view on a fresh canvas).
  const again = await openAs(browser, server.url, 'view');
  await again.waitForFunction(() => window.vlink.camera?.stats.drawn > 0 && window.vlink.scene?.robot);
  await again.click('#logout');
  await again.waitForSelector('#login:not([hidden])');
  await again.fill('#login-user', 'view');
  await again.fill('#login-password', PASSWORD);
  await again.click('#login-form button[type=submit]');
  await again.waitForSelector('#console:not([hidden])');
  await again.waitForFunction(() => window.vlink.camera?.stats.drawn > 5 && window.vlink.S.state !== null);
  assert.equal(await again.evaluate(() => window.vlink.camera.mode), 'worker');
  assert.equal(await again.evaluate(() => document.querySelectorAll('#camera').length), 1);
  assert.deepEqual(again.errors, []);
  await again.context().close();
});

/** Technician: from a staged fault to a previewed plan, through the UI. Returns the recovery. */
async function recoverAndPlan(page, joint, trueAngle, speedPct, preset = null) {
  try {
    await phase(page, 'fault_suspected');
  } catch (e) {
    await shot(page, 'failed-fault-suspected');
    const info = await page.evaluate(() => JSON.stringify({ phase: window.vlink.S.state?.workflow?.phase, n: window.vlink.stats.stateMessages, links: window.vlink.S.links, est: window.vlink.S.state?.joints?.estopped }));
    throw new Error(`${info}: ${e.message}`);
  }
  await page.click('[data-tab=workflow]');
  assert.equal(await page.getAttribute('#do-confirm', 'data-joint'), String(joint), 'suspected joint');
  await page.click('#do-confirm');
  await phase(page, 'joint_confirmed');
  await page.click('#do-use-calibration');
  await phase(page, 'calibrated');
  await page.click('#do-recover');
  await phase(page, 'angle_recovered');
  const r = (await stateOf(page)).workflow.recovery;
  assert.equal(r.joint, joint);
  assert.ok(Math.abs(r.angle_deg - trueAngle) < 0.15, `recovered ${r.angle_deg} deg, truth ${trueAngle}`);
  // The page says it, and draws the convergence (Fig. 4).
  assert.match(await page.textContent('#action h2'), new RegExp(`Joint ${joint}: ${r.angle_deg.toFixed(3)}`));
  await page.waitForSelector('#action .recovery-chart canvas');
  assert.ok(r.history.length >= 5, `history of ${r.history.length}`);
  await shot(page, `recovered-joint${joint}`);
  await page.click('#do-accept');
  await phase(page, 'angle_accepted');
  // The plan form fits its panel (nothing cut off at the tablet's width).
  await page.waitForSelector('#do-plan');
  const fit = await page.evaluate(() => {
    const tab = document.querySelector('.tab[data-tab="workflow"]');
    const b = document.querySelector('#do-plan').getBoundingClientRect();
    const t = tab.getBoundingClientRect();
    return { scroll: tab.scrollWidth, client: tab.clientWidth, right: b.right, tabRight: t.right };
  });
  assert.ok(fit.scroll <= fit.client && fit.right <= fit.tabRight + 1, `the plan form overflows: ${JSON.stringify(fit)}`);
  if (preset) await page.selectOption('#plan-preset', preset);
  await page.fill('#plan-speed', String(speedPct));
  await page.click('#do-plan');
  await phase(page, 'plan_previewed');
  await page.waitForFunction(() => window.vlink.S.plan && window.vlink.S.plan.id === window.vlink.S.state.workflow.current_plan);
  // The plan's card is shown: "previewed", or "refused" for one that fails validation.
  await page.waitForFunction(() => /previewed|refused/.test(document.querySelector('#action h2')?.textContent || '') && !document.querySelector('#action').textContent.includes('Loading'));
  return r;
}

/** Waits for the execution's end and asserts the camera verified it (else: the abort's reason). */
async function expectVerified(page, timeout = 90000) {
  await page.waitForFunction(() => ['verified', 'aborted'].includes(window.vlink?.S.state?.workflow?.phase), null, { timeout });
  const wf = (await stateOf(page)).workflow;
  assert.equal(wf.phase, 'verified', `aborted: ${wf.abort_reason} ${JSON.stringify(wf.verification)}`);
  return wf.verification;
}

/** Presses the approve button for `ms` milliseconds (the mouse stays on it). */
async function pressApprove(page) {
  // Where the card is taller than its panel (other fonts, say) the button is scrolled to first.
  await page.locator('#do-approve').scrollIntoViewIfNeeded();
  const box = await page.locator('#do-approve').boundingBox();
  await page.mouse.move(box.x + box.width / 2, box.y + box.height / 2);
  await page.mouse.down();
}

/** A press on approve let go after `ms` (a short one approves nothing). */
async function holdApprove(page, ms) {
  await pressApprove(page);
  await page.waitForTimeout(ms);
  await page.mouse.up();
}

/**
 * Approve held as a technician holds it: until the server says approved, and never sooner than
 * the 1.5 s hold. (A fixed 1.8 s hold once approved nothing on a loaded machine: the press
 * reached the page late, and the page's own clock counted less than 1.5 s.)
 */
async function holdToApprove(page) {
  const pressed = Date.now();
  await pressApprove(page);
  await phase(page, 'approved', 15000);
  const held = Date.now() - pressed;
  await page.mouse.up();
  assert.ok(held >= 1500, `approved after ${held} ms of pressure, sooner than the 1.5 s hold`);
}

async function stage(scenarioId) {
  if (!trainer) {
    trainer = await openAs(browser, server.url, 'train');
  }
  await trainer.click('[data-tab=trainer]');
  await trainer.click('#fault-clear');
  await phase(trainer, 'normal');
  await trainer.click(`[data-scenario=${scenarioId}]`);
  try {
    await phase(trainer, 'fault_suspected', 10000);
  } catch (e) {
    throw new Error(`staging ${scenarioId}: the trainer's page says "${await trainer.textContent('#toast').catch(() => '')}" (${e.message})`);
  }
}

test('the paper scenario (joint 3 at 50 deg, A to C): recovered, planned, and refused as out of reach', async () => {
  // The calibration run: planned, previewed, held to approve, executed by the simulated arm; the
  // calibration is stored when the run ends.
  await tech.click('#do-calibration-run');
  await phase(tech, 'plan_previewed');
  await tech.waitForFunction(() => /calibration run previewed/.test(document.querySelector('#action h2')?.textContent || ''), null, { timeout: 10000 });
  assert.match(await tech.textContent('#action'), /visits \d+ poses/);
  assert.match(await tech.textContent('#do-approve'), /calibration run/);
  await holdToApprove(tech);
  await tech.waitForSelector('#do-execute:not([disabled])');
  await tech.click('#do-execute');
  await phase(tech, 'executing');
  assert.match(await tech.textContent('#action h2'), /Calibrating/);
  await tech.waitForFunction(() => ['normal', 'aborted'].includes(window.vlink.S.state.workflow.phase), null, { timeout: 120000 });
  const after = (await stateOf(tech)).workflow;
  assert.equal(after.phase, 'normal', `the calibration run ended: ${after.abort_reason}`);
  assert.ok(after.calibration && after.calibration.rms_px < 1, JSON.stringify(after.calibration));
  // The card says so without a reload (it was left saying "no hand-eye calibration yet").
  await tech.waitForFunction(() => /hand-eye calibration \w+ \(/i.test(document.querySelector('#action').textContent), null, { timeout: 3000 });
  assert.doesNotMatch(await tech.textContent("#action"), /no hand-eye calibration yet/i);
  await stage('fig6');
  await recoverAndPlan(tech, 3, 50, 10);
  const text = await tech.textContent('#action');
  assert.match(text, /fails validation/);
  assert.match(text, /cannot be approved/);
  assert.match(text, /place point/);
  assert.equal(await tech.$('#do-approve'), null, 'an approve button for a failed plan');
  assert.equal(await tech.$('#plan-offer'), null, 'no place within 5 cm validates, none is offered');
  // The three paths are in the 3D view.
  assert.equal(await tech.evaluate(() => window.vlink.scene.paths.children.length), 3);
  // A refused plan looks refused: the pill and the heading say so, the reason comes first.
  await tech.waitForFunction(() => document.querySelector('#phase').textContent.startsWith('Plan refused'));
  assert.equal(await tech.getAttribute('#phase', 'data-phase'), 'plan_refused');
  assert.match(await tech.textContent('#plan-heading'), /refused/);
  assert.equal(await tech.evaluate(() => document.querySelector('#plan-heading').nextElementSibling.id), 'refusal-reason');
  assert.match(await tech.textContent('#refusal-reason'), /^Why: .{10,}/);
  // In view: the new card starts at the top of its panel (not where the form was scrolled to).
  const inView = await tech.evaluate(() => {
    const t = document.querySelector('.tab[data-tab="workflow"]').getBoundingClientRect();
    const r = document.querySelector('#refusal-reason').getBoundingClientRect();
    return r.top >= t.top && r.bottom <= t.bottom;
  });
  assert.ok(inView, 'the refusal is out of view');
  await shot(tech, '02-paper-case-refused');
  // And its next step: with no offer, the paper's nearer place, A to B, which validates.
  const before = await tech.evaluate(() => window.vlink.S.state.workflow.current_plan);
  await tech.click('#do-plan-ab');
  await tech.waitForFunction((b) => window.vlink.S.state.workflow.current_plan !== b && window.vlink.S.plan?.id === window.vlink.S.state.workflow.current_plan, before);
  assert.equal(await tech.evaluate(() => window.vlink.S.plan.ok), true, 'A to B validates with joint 3 at 50 deg');
  await tech.waitForSelector('#do-approve');
  assert.equal(await tech.textContent('#phase'), 'Plan previewed');
  await shot(tech, '02b-paper-case-a-to-b');
});

test('joint 4 locked at 200 deg: recover, preview, hold to approve, execute, verified', async () => {
  await stage('j4');
  await recoverAndPlan(tech, 4, 200, 50);
  await tech.click('[data-tab=plan]');
  await tech.waitForSelector('#chart-joints canvas');
  await tech.waitForSelector('#chart-rpy canvas');
  // Scrubbing moves the ghost arm.
  await tech.fill('#scrub-t', '600');
  await tech.dispatchEvent('#scrub-t', 'input');
  const ghost = await tech.evaluate(() => window.vlink.scene.ghost.visible);
  assert.equal(ghost, true);
  await shot(tech, '03-plan-preview');
  await tech.click('[data-tab=workflow]');

  // A viewer sees the plan but has no approve button, and the server refuses one anyway.
  viewer = await openAs(browser, server.url, 'view');
  await phase(viewer, 'plan_previewed');
  await viewer.waitForFunction(() => window.vlink.S.plan !== null);
  assert.equal(await viewer.$('#do-approve'), null);
  assert.match(await viewer.textContent('#action'), /technician approves/);
  const { id, hash } = await viewer.evaluate(() => window.vlink.S.plan);
  const status = await viewer.evaluate(async ([i, h]) => (await fetch(`/api/plans/${i}/approve`, {
    method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify({ hash: h }),
  })).status, [id, hash]);
  assert.equal(status, 403);
  await shot(viewer, '04-viewer-cannot-approve');

  // Hold-to-confirm: a short press approves nothing; 1.5 s of pressure does.
  await holdApprove(tech, 400);
  await tech.waitForTimeout(1500);
  assert.equal((await stateOf(tech)).workflow.phase, 'plan_previewed', 'a short press approved');
  assert.match(await tech.textContent('#do-approve'), new RegExp(`Hold to approve ${id} .*${hash.slice(0, 12)}`));
  await holdToApprove(tech);
  await tech.click('#do-execute');
  await phase(tech, 'executing');
  await shot(tech, '05-executing');
  await expectVerified(tech);
  const v = (await stateOf(tech)).workflow.verification;
  assert.equal(v.verified, true);
  assert.match(await tech.textContent('#action'), /Verified/);
  assert.match(await tech.textContent('#action'), /the tool \d+\.\d mm \(median\) from where the model does/);
  assert.match(await tech.textContent('#verified-end'), /ended on the plan's last waypoint/);
  assert.ok(v.tool_vs_model_mm <= v.tolerance_mm && v.end_error_mm <= 1, JSON.stringify(v));
  await shot(tech, '06-verified');
});

test('a place beyond the reach: refused, and the offered nearest place clicked through to verified', async () => {
  // Joint 4 locked at 200 deg again, from home; the task places at the far edge of the table.
  await stage('j4');
  await recoverAndPlan(tech, 4, 200, 50);
  await tech.click('#action details summary');
  const place = '#action details .plan-form fieldset[data-name=place] input';
  await tech.locator(place).nth(0).fill('-0.23');
  await tech.locator(place).nth(1).fill('-0.73');
  await tech.locator(place).nth(2).fill('0.03');
  await tech.fill('#action details #plan-speed', '50');
  const before = await tech.evaluate(() => window.vlink.S.state.workflow.current_plan);
  await tech.click('#action details #do-plan');
  await tech.waitForFunction((old) => window.vlink.S.plan && window.vlink.S.plan.id !== old
    && window.vlink.S.plan.id === window.vlink.S.state.workflow.current_plan, before);
  const refused = await tech.evaluate(() => window.vlink.S.plan);
  assert.ok(refused.plans.offer, `no offer: ok=${refused.ok} ${JSON.stringify(refused.plans.adapted.report.reasons)} from ${JSON.stringify(refused.plans.adapted.waypoints[0].q_deg)}`);
  await tech.waitForSelector('#plan-offer');
  assert.equal(refused.ok, false);
  assert.equal(await tech.$('#do-approve'), null, 'an approve button for a failed plan');
  assert.match(await tech.textContent('#plan-offer'), /nearest place that validates is .* mm toward the arm's base/);
  await shot(tech, '06b-beyond-reach-offered');
  await tech.click('#do-plan-offer');
  await tech.waitForFunction((old) => window.vlink.S.plan && window.vlink.S.plan.id !== old
    && window.vlink.S.plan.id === window.vlink.S.state.workflow.current_plan, refused.id);
  const near = await tech.evaluate(() => window.vlink.S.plan);
  assert.equal(near.ok, true);
  assert.deepEqual(near.plans.adapted.waypoints.at(-1).target_position_m.slice(0, 2), refused.plans.offer.place_m.slice(0, 2));
  await tech.waitForSelector('#do-approve');
  await holdToApprove(tech);
  await tech.click('#do-execute');
  await expectVerified(tech);
  assert.equal((await stateOf(tech)).workflow.verification.verified, true);
  await shot(tech, '06c-offered-place-verified');
});

test('e-stop halts a running plan', async () => {
  await stage('j4');
  await recoverAndPlan(tech, 4, 200, 10, 'j4'); // the form keeps the last task asked: A to C again
  await holdToApprove(tech);
  await tech.click('#do-execute');
  await phase(tech, 'executing');
  await tech.waitForFunction(() => (window.vlink.S.state.joints.executing?.fraction ?? 0) > 0.05);
  await tech.tap('#estop');
  await phase(tech, 'aborted', 5000);
  const a = (await stateOf(tech)).joints;
  await tech.waitForTimeout(600);
  const b = (await stateOf(tech)).joints;
  assert.equal(b.estopped, true);
  assert.equal(b.executing, null);
  for (let i = 0; i < 6; i++) assert.ok(Math.abs(a.q_cmd_deg[i] - b.q_cmd_deg[i]) < 0.01, `joint ${i + 1} still moving`);
  assert.match(await tech.textContent('#phase'), /E-STOPPED/);
  await shot(tech, '07-estopped');
  // Released by the technician, nothing moves; then the next plan can be previewed from there.
  assert.equal(await tech.$('#do-plan'), null, 'a plan form while e-stopped');
  await tech.click('#do-release');
  await tech.waitForFunction(() => window.vlink.S.state.joints.estopped === false);
  const c = (await stateOf(tech)).joints;
  for (let i = 0; i < 6; i++) assert.ok(Math.abs(c.q_cmd_deg[i] - b.q_cmd_deg[i]) < 0.01, `releasing moved joint ${i + 1}`);
  await tech.waitForSelector('#do-plan');
  await tech.click('#do-plan');
  await phase(tech, 'plan_previewed');
  await shot(tech, '07b-replanned-after-estop');
});

test('the trainer runs the Table II sweep and sees it as a heat map', async () => {
  await trainer.click('[data-tab=trainer]');
  await trainer.click('#sweep-run');
  await trainer.waitForSelector('.heat td.ok');
  const cells = await trainer.$$eval('.heat td', (tds) => tds.map((t) => t.className));
  assert.equal(cells.length, 42);
  assert.ok(cells.includes('ok') && cells.includes('fail'));
  await trainer.click('.heat td[data-joint="3"][data-angle="50"]');
  assert.match(await trainer.textContent('.sweep-detail'), /Joint 3 at 50°/);
  await shot(trainer, '08-sweep');
});

test('the audit log shows who did what', async () => {
  await tech.click('[data-tab=audit]');
  await tech.waitForFunction(() => document.querySelectorAll('#audit-rows tr').length > 5);
  const text = await tech.textContent('#audit-rows');
  // In words, not the API's snake_case.
  for (const action of ['confirmed the broken joint', 'recovered the angle', 'approved a plan', 'pressed E-STOP']) assert.ok(text.includes(action), `no "${action}" in the audit`);
  assert.doesNotMatch(text, /\b[a-z]+_[a-z_]+\b/, 'snake_case in the audit');
  assert.match(text, /tech \(technician\)/);
  // The recordings, with their downloads: a recovery's bundle and MCAP, fetched as the page's
  // user (its session cookie) is an MCAP file.
  await tech.waitForSelector('#recording-rows tr[data-recording^="rec-"]');
  const row = tech.locator('#recording-rows tr[data-recording^="rec-"]').first();
  assert.deepEqual(await row.locator('a.download').allTextContents(), ['bundle (tar)', 'MCAP']);
  const href = await row.locator('a.download', { hasText: 'MCAP' }).getAttribute('href');
  const head = await tech.evaluate(async (h) => {
    const r = await fetch(h);
    return { status: r.status, type: r.headers.get('content-type'), magic: Array.from(new Uint8Array(await r.arrayBuffer()).slice(0, 8)) };
  }, href);
  assert.equal(head.status, 200);
  assert.equal(head.type, 'application/x-mcap');
  assert.deepEqual(head.magic, [0x89, 0x4d, 0x43, 0x41, 0x50, 0x30, 0x0d, 0x0a]);
  await shot(tech, '09-audit');
});

test('the page says when the link drops and comes back by itself (server killed and restarted)', async () => {
  await tech.click('[data-tab=workflow]');
  const before = await tech.evaluate(() => window.vlink.stats.stateMessages);
  const startedBefore = (await stateOf(tech)).server.started_unix;
  // Every text the banner shows, kept as it changes (a quick restart can be over before a
  // reading of the banner after it).
  await tech.evaluate(() => {
    window.bannerTexts = [];
    const banner = document.querySelector('#banner');
    new MutationObserver(() => window.bannerTexts.push(banner.textContent))
      .observe(banner, { childList: true, characterData: true, subtree: true, attributes: true });
  });
  await server.restart();
  await tech.waitForFunction(() => window.bannerTexts.some((t) => /reconnecting by itself/.test(t)), null, { timeout: 10000 })
    .catch(() => {});
  const sawDrop = await tech.evaluate(() => window.bannerTexts.join(' | '));
  assert.match(sawDrop, /reconnecting by itself/);
  await tech.waitForFunction(() => document.querySelector('#link').dataset.up === 'true' && document.querySelector('#banner').hidden, null, { timeout: 20000 });
  const drawn = await tech.evaluate(() => window.vlink.camera.stats.drawn);
  await tech.waitForFunction((n) => window.vlink.camera.stats.drawn > n && window.vlink.stats.stateMessages > 0, drawn, { timeout: 10000 });
  assert.ok((await tech.evaluate(() => window.vlink.stats.stateMessages)) > before);
  // The restarted server came up stopped and safe, the page shows it (once its first document
  // is drawn: the link is up when the socket opens, a frame before that).
  await tech.waitForFunction((t) => window.vlink.S.state.server.started_unix !== t, startedBefore, { timeout: 10000 });
  assert.equal((await stateOf(tech)).workflow.phase, 'normal');
  assert.equal(await tech.isVisible('#console'), true, 'the session survived the restart');
  await shot(tech, '10-reconnected');
});

for (const [name, viewport] of [['landscape', { width: 1024, height: 768 }], ['portrait', { width: 768, height: 1024 }]]) {
  test(`tablet ${name} ${viewport.width}x${viewport.height}: everything fits, e-stop on screen, large targets`, async () => {
    const page = await openAs(browser, server.url, 'tech', viewport);
    await page.waitForFunction(() => window.vlink.camera?.stats.drawn > 0);
    const m = await page.evaluate(() => {
      const r = (s) => document.querySelector(s).getBoundingClientRect();
      return {
        scrollW: document.documentElement.scrollWidth,
        estop: r('#estop').toJSON(),
        scene: r('#scene').toJSON(),
        camera: r('#camera').toJSON(),
        panel: r('.panel').toJSON(),
        small: [...document.querySelectorAll('button')].filter((b) => b.offsetParent && b.getBoundingClientRect().height < 44).map((b) => b.textContent),
      };
    });
    assert.ok(m.scrollW <= viewport.width, `page scrolls sideways: ${m.scrollW}`);
    assert.ok(m.estop.top >= 0 && m.estop.bottom <= viewport.height && m.estop.right <= viewport.width, 'e-stop off screen');
    assert.ok(m.estop.width >= 88 && m.estop.height >= 56, 'e-stop too small to hit');
    for (const k of ['scene', 'camera', 'panel']) {
      assert.ok(m[k].width > 250 && m[k].height > 180, `${k} is ${m[k].width}x${m[k].height}`);
      assert.ok(m[k].bottom <= viewport.height + 1 && m[k].right <= viewport.width + 1, `${k} leaves the screen`);
    }
    assert.deepEqual(m.small, [], 'buttons under 44 px');
    assert.deepEqual(page.errors, []);
    await shot(page, `11-tablet-${name}`);
    await page.context().close();
  });
}
