// The simulated cell's front layout (`vlink serve --sim-layout front`): the camera on a stand in
// front of the arm, the tag on the side of the hand. The paper's fault (joint 3 locked at 50
// deg), pick at A and place at B on a tablet, with a finger: the camera sees the tag at the grip
// and at the release, and the verified card says how far it puts the tool from each point.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { apiAs, fingerHold, openAs, phase, shot, useCell } from './harness.mjs';

const cell = useCell({ timeScale: 10, simLayout: 'front' });

test('front layout: A to B on a tablet, the grip and the release verified by the camera', async () => {
  const { url } = cell.server;
  const tech = await apiAs(url, 'tech');
  const train = await apiAs(url, 'train');
  const page = await openAs(cell.browser, url, 'tech', { width: 768, height: 1024 });
  await phase(page, 'normal');
  // This camera sees the tag at home.
  await page.waitForFunction(() => window.vlink.S.state.camera?.tag_in_view === true);
  // The healthy arm's calibration (the off-line one: the calibration run's own browser test is
  // acceptance.test.mjs), then the trainer's fault.
  const cal = await tech.call('POST', '/api/calibration/hand-eye', {});
  assert.equal(cal.status, 200, JSON.stringify(cal.body));
  const staged = await train.call('POST', '/api/faults', { joint: 3, kind: 'locked', angle_deg: 50 });
  assert.equal(staged.status, 200, JSON.stringify(staged.body));
  await phase(page, 'fault_suspected');
  await page.tap('#do-confirm');
  await phase(page, 'joint_confirmed');
  await page.tap('#do-use-calibration');
  await phase(page, 'calibrated');
  await page.tap('#do-recover');
  await phase(page, 'angle_recovered');
  const r = await page.evaluate(() => window.vlink.S.state.workflow.recovery);
  assert.ok(Math.abs(r.angle_deg - 50) < 0.15, `recovered ${r.angle_deg} deg, truth 50`);
  await page.tap('#do-accept');
  await phase(page, 'angle_accepted');
  const plan = await tech.call('POST', '/api/plans', { task: 'pick_and_place', pick_m: [0.16, -0.25, 0.02], place_m: [-0.16, -0.25, 0.02], speed_scale: 0.5 });
  assert.equal(plan.status, 201, JSON.stringify(plan.body));
  assert.equal(plan.body.ok, true, JSON.stringify(plan.body.plans?.adapted?.report));
  await phase(page, 'plan_previewed');
  await page.waitForSelector('#do-approve');
  await fingerHold(page, '#do-approve', 2500);
  await phase(page, 'approved');
  await page.waitForSelector('#do-execute:not([disabled])');
  await page.tap('#do-execute');
  await phase(page, 'executing');
  await page.waitForFunction(() => ['verified', 'aborted'].includes(window.vlink.S.state.workflow.phase), null, { timeout: 180000 });
  const wf = await page.evaluate(() => window.vlink.S.state.workflow);
  assert.equal(wf.phase, 'verified', `aborted: ${wf.abort_reason} ${JSON.stringify(wf.verification)}`);
  const v = wf.verification;
  assert.equal(v.grips_seen, 2, JSON.stringify(v.grips));
  console.log(`  at the grip and the release: ${v.grips.map((g) => `${g.at} ${g.camera_frames} frames, ${g.camera_error_mm?.toFixed(2)} mm`).join("; ")}`);
  for (const g of v.grips) {
    // A 0.5 s gripper hold: 11-15 frames idle, more on a loaded machine (the simulated world
    // waits for the camera; its first tick at a grip still has the motion's lead). Was 4-5.
    assert.ok(g.camera_frames >= 8 && g.camera_error_mm <= 10, JSON.stringify(g));
    const line = await page.textContent(`.verified-grip[data-at="${g.at}"]`);
    assert.match(line, new RegExp(`the camera saw the tag in ${g.camera_frames} frames at rest there and puts the tool ${g.camera_error_mm.toFixed(1)} mm from the point`));
  }
  await shot(page, 'front-layout-tablet-verified-at-the-grips');
  assert.deepEqual(page.errors, [], 'console errors');
  await page.context().close();
});
