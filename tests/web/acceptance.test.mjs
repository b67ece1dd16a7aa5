// The paper's acceptance case in the browser: joint 3 locked at 50 deg, pick at A
// (0.16, -0.25, 0.02) and place at B (-0.16, -0.25, 0.02) m, through to `verified`. A technician
// on a phone does every step with a finger: the calibration run on the healthy arm (planned,
// held to approve, executed; its buttons take no bare click), then, after the trainer stages the
// fault, confirms joint 3, uses the calibration, recovers and accepts the angle, types the task,
// previews it, holds to approve and taps Execute; the camera verifies the run.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { readFile } from 'node:fs/promises';
import { apiAs, fingerHold, layoutProblems, openAs, phase, shot, useCell } from './harness.mjs';

const cell = useCell();
const A = [0.16, -0.25, 0.02];
const B = [-0.16, -0.25, 0.02];
const SPEED_PCT = 50;

/** A tap on a button once it takes presses (Execute and the calibration run arm after drawing). */
async function tapWhenArmed(page, selector) {
  await page.waitForSelector(`${selector}:not([disabled])`);
  await page.tap(selector);
}

/** Waits until the page holds the plan the server calls current, and its card shows it. */
async function planShown(page, kindWords) {
  await page.waitForFunction(() => window.vlink.S.plan && window.vlink.S.plan.id === window.vlink.S.state.workflow.current_plan);
  await page.waitForFunction((w) => new RegExp(w).test(document.querySelector('#action h2')?.textContent || ''), kindWords);
  return page.evaluate(() => window.vlink.S.plan);
}

/** Holds approve, then taps Execute with a fresh finger, and waits for the run to start. */
async function approveAndExecute(page) {
  await page.waitForSelector('#do-approve');
  await fingerHold(page, '#do-approve', 2200);
  await phase(page, 'approved');
  await tapWhenArmed(page, '#do-execute');
  await phase(page, 'executing');
}

test('the paper\'s acceptance case on a phone: joint 3 locked at 50 deg, A to B, verified', async () => {
  const { url } = cell.server;
  const tech = await apiAs(url, 'tech');
  const train = await apiAs(url, 'train');
  const page = await openAs(cell.browser, url, 'tech', { width: 390, height: 844 });
  await phase(page, 'normal');

  // The calibration run, on the healthy arm. Its button takes a press of its own: a bare click
  // (a release that began elsewhere) plans nothing, the tap after it plans one run; so does
  // "Plan it again" on the run's preview.
  const runsPlanned = async () => (await tech.call('GET', '/api/audit')).body.entries.filter((e) => e.action === 'calibration_run_previewed').length;
  const bareClick = async (selector) => {
    await page.waitForSelector(`${selector}:not([disabled])`);
    await page.evaluate((s) => document.querySelector(s).click(), selector);
  };
  await bareClick('#do-calibration-run');
  await tapWhenArmed(page, '#do-calibration-run');
  await phase(page, 'plan_previewed');
  const first = await planShown(page, 'calibration run previewed');
  assert.equal(await runsPlanned(), 1, 'a bare click planned a calibration run');
  assert.match(await page.textContent('#do-calibration-run'), /Plan it again/);
  await bareClick('#do-calibration-run');
  await tapWhenArmed(page, '#do-calibration-run');
  await page.waitForFunction((id) => window.vlink.S.state.workflow.current_plan !== id, first.id);
  await planShown(page, 'calibration run previewed');
  assert.equal(await runsPlanned(), 2, 'a bare click on "Plan it again" planned a calibration run');
  await approveAndExecute(page);
  await page.waitForFunction(() => ['normal', 'aborted'].includes(window.vlink.S.state.workflow.phase), null, { timeout: 180000 });
  const calibrated = await page.evaluate(() => window.vlink.S.state.workflow);
  assert.equal(calibrated.phase, 'normal', `the calibration run ended: ${calibrated.abort_reason}`);
  assert.ok(calibrated.calibration?.rms_px < 1, JSON.stringify(calibrated.calibration));

  // The trainer locks joint 3 at 50 deg.
  const staged = await train.call('POST', '/api/faults', { joint: 3, kind: 'locked', angle_deg: 50 });
  assert.equal(staged.status, 200, JSON.stringify(staged.body));
  await phase(page, 'fault_suspected');
  assert.equal(await page.getAttribute('#do-confirm', 'data-joint'), '3', 'the suspected joint');
  await page.tap('#do-confirm');
  await phase(page, 'joint_confirmed');
  await page.tap('#do-use-calibration');
  await phase(page, 'calibrated');
  await page.tap('#do-recover');
  await phase(page, 'angle_recovered');
  const r = await page.evaluate(() => window.vlink.S.state.workflow.recovery);
  assert.equal(r.joint, 3);
  assert.ok(Math.abs(r.angle_deg - 50) < 0.15, `recovered ${r.angle_deg} deg, truth 50`);
  // The look motion: planned by a tap, previewed, approved by hold, executed; the angle is then
  // recovered over the start and 3 more views, joint 3 never commanded to move.
  await tapWhenArmed(page, '#do-look');
  const look = await planShown(page, 'look motion previewed');
  assert.equal(look.plans.kind, 'look');
  assert.ok(look.plans.adapted.waypoints.every((w) => Math.abs(w.q_deg[2] - look.plans.planned_with_deg) < 1e-9), 'joint 3 commanded to move');
  assert.match(await page.textContent('#action'), /Joint 3 stays at/);
  await approveAndExecute(page);
  await phase(page, 'angle_recovered', 90000);
  const r2 = await page.evaluate(() => window.vlink.S.state.workflow.recovery);
  // 4 views held; this cell runs 10 times faster than real time, so a hold is about 4 frames and
  // one may fall short of the 2 still frames a view needs.
  assert.ok(r2.configurations >= 3 && r2.configurations <= 4, JSON.stringify(r2));
  assert.ok(Math.abs(r2.angle_deg - 50) < 0.15, `recovered ${r2.angle_deg} deg over the look, truth 50`);
  await page.waitForFunction(() => /in [34] views/.test(document.querySelector('#action')?.textContent || ''));
  await page.tap('#do-accept');
  await phase(page, 'angle_accepted');

  // The task, typed: pick at A, place at B.
  await page.waitForSelector('#do-plan');
  assert.equal(await page.inputValue('#plan-task'), 'pick_and_place');
  for (const [name, p] of [['pick', A], ['place', B]]) {
    const inputs = page.locator(`#action .plan-form fieldset[data-name=${name}] input`);
    for (let i = 0; i < 3; i++) {
      await inputs.nth(i).tap();
      await inputs.nth(i).fill(String(p[i]));
    }
  }
  await page.tap('#plan-speed');
  await page.fill('#plan-speed', String(SPEED_PCT));
  await page.tap('#do-plan');
  await phase(page, 'plan_previewed');
  const plan = await planShown(page, 'previewed|refused');
  const reasons = plan.plans.adapted.report.reasons || [];
  assert.equal(plan.ok, true, `A to B with joint 3 at 50 deg refused: ${reasons.join('; ')}`);
  assert.deepEqual(plan.plans.request.pick_m, A);
  assert.deepEqual(plan.plans.request.place_m, B);
  const end = plan.plans.adapted.waypoints.at(-1).target_position_m;
  assert.ok(Math.hypot(end[0] - B[0], end[1] - B[1]) < 0.001, `the plan ends at ${end}, not above B`);
  await shot(page, 'acceptance-phone-a-to-b-previewed');

  await approveAndExecute(page);
  await shot(page, 'acceptance-phone-a-to-b-executing');
  // The fingers close at A (the page's state stream says so while the arm carries the part).
  await page.waitForFunction(() => window.vlink.S.state.joints.fingers_closed_pct > 99, null, { timeout: 120000 });
  await page.waitForFunction(() => ['verified', 'aborted'].includes(window.vlink.S.state.workflow.phase), null, { timeout: 180000 });
  const wf = await page.evaluate(() => window.vlink.S.state.workflow);
  assert.equal(wf.phase, 'verified', `aborted: ${wf.abort_reason} ${JSON.stringify(wf.verification)}`);
  const v = wf.verification;
  assert.equal(v.verified, true);
  assert.ok(v.tool_vs_model_mm <= v.tolerance_mm && v.end_error_mm <= 1, JSON.stringify(v));
  await page.waitForSelector('#verified-end');
  assert.match(await page.textContent('#action h2'), /Verified/);
  // Opened again at B; the grip and the release each have their line, and this simulated
  // camera, placed for the tag at home, does not see them: the card says so, not "seen".
  assert.ok((await page.evaluate(() => window.vlink.S.state.joints.fingers_closed_pct)) < 1, 'the fingers did not open at B');
  assert.deepEqual(v.grips.map((g) => g.at), ['grip', 'release'], JSON.stringify(v.grips));
  for (const at of ['grip', 'release']) {
    assert.match(await page.textContent(`.verified-grip[data-at="${at}"]`), /not seen by the camera/);
  }
  await shot(page, 'acceptance-phone-a-to-b-verified');

  // The Audit tab on the phone: the recordings of the runs (the calibration run and the look
  // motion at least; the task's ends a second after it stops), each download a finger's size and
  // on the screen with the E-STOP; a tap on the calibration run's MCAP downloads it.
  await page.tap('button[data-tab=audit]');
  await page.waitForFunction(() => document.querySelectorAll('#recording-rows tr[data-recording^="plan-"]').length >= 2, null, { timeout: 15000 });
  const kinds = await page.locator('#recording-rows tr[data-recording^="plan-"] td:nth-child(2)').allTextContents();
  assert.ok(kinds.some((k) => k.startsWith('calibration plan-')) && kinds.some((k) => k.startsWith('look plan-')), `the runs' recordings: ${kinds}`);
  const { problems, controls } = await layoutProblems(page);
  assert.ok(controls >= 4, `only ${controls} controls seen on the Audit tab`);
  const links = await page.locator('#recording-rows a.download').count();
  assert.ok(links >= 3, `only ${links} download links checked`);
  assert.deepEqual(problems, [], 'the Audit tab with recordings on a phone');
  const calibration = page.locator('#recording-rows tr[data-recording^="plan-"]', { hasText: 'calibration plan-' }).first();
  const runId = await calibration.getAttribute('data-recording');
  const link = calibration.locator('a.download', { hasText: 'MCAP' });
  await link.scrollIntoViewIfNeeded();
  const [download] = await Promise.all([page.waitForEvent('download'), link.tap()]);
  assert.equal(download.suggestedFilename(), `${runId}.mcap`);
  const file = await download.path();
  const magic = (await readFile(file)).subarray(0, 8);
  assert.deepEqual([...magic], [0x89, 0x4d, 0x43, 0x41, 0x50, 0x30, 0x0d, 0x0a], 'the download is not an MCAP file');
  await shot(page, 'acceptance-phone-recordings');

  // The audit: the technician did each step, and the plan that ran is the one approved.
  const entries = (await tech.call('GET', '/api/audit')).body.entries;
  const by = (action) => entries.filter((e) => e.action === action);
  for (const a of ['joint_confirmed', 'calibration_reused', 'angle_recovered', 'angle_accepted', 'plan_approved', 'plan_executing']) {
    assert.ok(by(a).some((e) => e.user === 'tech'), `no "${a}" by the technician: ${entries.slice(0, 12).map((e) => e.action).join(' ')}`);
  }
  assert.ok(by('verified').length >= 1, 'the run is not audited as verified');
  assert.equal(by('plan_approved')[0].plan_hash, plan.hash, 'the approval names another plan');
  assert.deepEqual(page.errors, [], 'console errors');
  await page.context().close();
});
