// One truth for every viewer, and a bad day: a viewer's tablet, a reloaded page and a second
// technician's tablet show the plan the server holds (its paths, its card, its task); the
// calibration, the audit and the recovery arrive by themselves; a camera that loses the tag is
// warned of during the run, and after a blind run the card says how to bring the tag back; the
// 3D view frames the arm, labels the paper's points and explains its colours; the preview's Play
// bar is gone while the plan runs; the Joints tab shows the accepted angle beside the dead reading.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { apiAs, openAs, phase, shot, useCell, waitPhase } from './harness.mjs';

const cell = useCell();


const ok = (r, what) => assert.ok(r.status >= 200 && r.status < 300, `${what}: ${r.status} ${JSON.stringify(r.body)}`);

/** Everything the 3D view draws of the arm (and the ghost, when shown) is inside its canvas. */
async function framed(page) {
  return page.evaluate(() => {
    const s = window.vlink.scene;
    const robots = [s.robot, ...(s.ghost?.visible ? [s.ghost] : [])];
    return robots.flatMap((r) => s.armCorners(r).map((c) => s.project(c))).filter((p) => !p.inside);
  });
}

test('every viewer sees the same plan, calibration, audit and recovery, pushed; a blind run says how to bring the tag back', async () => {
  const { url } = cell.server;
  const tech = await apiAs(url, 'tech');
  const train = await apiAs(url, 'train');
  const viewer = await openAs(cell.browser, url, 'view', { width: 1180, height: 820 });
  await viewer.waitForFunction(() => window.vlink.scene?.robot && window.vlink.S.state);
  assert.match(await viewer.textContent('#action'), /no hand-eye calibration yet/i);

  // The 3D view: the arm inside the view, the points labelled, the colours explained.
  assert.deepEqual(await framed(viewer), [], 'the arm leaves the 3D view');
  const labels = await viewer.evaluate(() => window.vlink.scene.labels());
  assert.deepEqual(labels.map((l) => l.name).sort(), ['A', 'B', 'C']);
  for (const l of labels) assert.ok(l.drawn && l.inside, `label ${l.name}: ${JSON.stringify(l)}`);
  const legend = await viewer.textContent('#legend');
  for (const words of ['arm, as vlink believes it', 'broken joint', 'healthy', 'unadapted', 'adapted', 'preview', 'A, B, C']) {
    assert.ok(legend.includes(words), `the legend lacks "${words}": ${legend}`);
  }

  // A calibration made elsewhere shows on the viewer's card by itself (finding 6).
  ok(await tech.call('POST', '/api/calibration/hand-eye'), 'calibrate');
  await viewer.waitForFunction(() => /hand-eye calibration \w+ \(/i.test(document.querySelector('#action').textContent), null, { timeout: 3000 });

  // The audit, open on the viewer's tablet, grows by itself, in words (finding 9).
  await viewer.click('[data-tab=audit]');
  await viewer.waitForFunction(() => /calibrated hand-eye/.test(document.querySelector('#audit-rows').textContent), null, { timeout: 3000 });
  ok(await train.call('POST', '/api/faults', { joint: 4, kind: 'locked', angle_deg: 200 }), 'stage');
  await viewer.waitForFunction(() => /staged a fault/.test(document.querySelector('#audit-rows').textContent), null, { timeout: 3000 });
  assert.equal(await viewer.$('#audit-refresh'), null, 'a refresh button: the audit should not need one');
  await viewer.click('[data-tab=workflow]');

  await waitPhase(tech, ['fault_suspected']);
  for (const [path, body] of [['/api/fault/confirm', { joint: 4 }], ['/api/calibration/hand-eye'], ['/api/recovery'], ['/api/recovery/accept']]) {
    ok(await tech.call('POST', path, body), path);
  }
  const truth = 200;
  // The Joints tab: the dead encoder's reading, and beside it the angle plans are made with.
  await viewer.click('[data-tab=joints]');
  const row = await viewer.waitForSelector('#joint-rows tr[data-joint="4"].confirmed');
  await viewer.waitForFunction(() => /accepted, used for plans/.test(document.querySelector('#joint-rows tr[data-joint="4"]').textContent), null, { timeout: 3000 });
  const rowText = await row.textContent();
  const shown = Number(rowText.match(/camera: (-?[\d.]+)°/)[1]);
  assert.ok(Math.abs(shown - truth) < 0.2, `the Joints tab shows ${shown}°, truth ${truth}°: ${rowText}`);
  assert.match(rowText, /encoder dead/);
  await viewer.click('[data-tab=workflow]');

  // A plan asked from node (another tablet): at 37 % speed, so its task is recognisably its own.
  const plan = await tech.call('POST', '/api/plans', { task: 'pick_and_place', pick_m: [0.16, -0.25, 0.02], place_m: [-0.16, -0.5, 0.03], speed_scale: 0.37 });
  assert.equal(plan.status, 201, JSON.stringify(plan.body));
  assert.equal(plan.body.ok, true);
  assert.equal(plan.body.plans.request.speed_scale, 0.37);
  const id = plan.body.id;
  const paths = (page) => page.evaluate(() => window.vlink.scene.paths.children.length);
  await viewer.waitForFunction((pid) => window.vlink.S.plan?.id === pid, id);
  assert.equal(await paths(viewer), 3, 'the viewer does not draw the three paths');
  // After a reload the same (the plan arrives before the 3D view has loaded).
  await viewer.reload();
  await viewer.waitForSelector('#console:not([hidden])'); // the session's cookie logs it in again
  await viewer.waitForFunction((pid) => window.vlink.S.plan?.id === pid && window.vlink.scene?.robot, id);
  await viewer.waitForFunction(() => window.vlink.scene.paths.children.length === 3, null, { timeout: 3000 });
  assert.match(await viewer.textContent('#action h2'), new RegExp(`^${id} previewed`));
  assert.equal(await viewer.isVisible('#scrub'), true, 'no preview bar for a previewed plan');
  assert.deepEqual(await framed(viewer), [], 'the arm or its ghost leaves the 3D view');
  await shot(viewer, 'viewers-landscape-plan-after-reload');

  // A second technician's tablet: the approve button names the task the server planned, the
  // form starts from it, and a short tap says to keep holding (finding 9).
  const t2 = await openAs(cell.browser, url, 'tech', { width: 820, height: 1180 });
  await t2.waitForSelector('#do-approve');
  await t2.waitForFunction(() => window.vlink.scene?.paths.children.length === 3, null, { timeout: 5000 });
  assert.match(await t2.textContent('#do-approve'), new RegExp(`${id} \\(pick and place, hash ${plan.body.hash.slice(0, 12)}`));
  await t2.click('#action details summary');
  assert.equal(await t2.inputValue('#plan-speed'), '37', 'the form does not start from the plan the server holds');
  await t2.locator('#do-approve').scrollIntoViewIfNeeded();
  const box = await t2.locator('#do-approve').boundingBox();
  await t2.touchscreen.tap(box.x + box.width / 2, box.y + box.height / 2);
  await t2.waitForSelector('.hold-hint');
  assert.match(await t2.textContent('.hold-hint'), /keep holding for 1\.5 s/);
  assert.equal(await tech.phase(), 'plan_previewed', 'a tap approved');
  await shot(t2, 'viewers-portrait-keep-holding');

  // Approved, then the trainer covers the camera: the run is blind from its start.
  ok(await tech.call('POST', `/api/plans/${id}/approve`, { hash: plan.body.hash }), 'approve');
  ok(await train.call('POST', '/api/sim/camera', { covered: true }), 'cover');
  await viewer.waitForFunction(() => window.vlink.S.state.camera.frames_without_tag >= 15 && window.vlink.S.state.camera.lens_covered);
  ok(await tech.call('POST', `/api/plans/${id}/execute`), 'execute');
  await phase(viewer, 'executing');
  // During the run: the warning, and no preview bar or ghost (the live arm is what to watch).
  await viewer.waitForSelector('#tag-watch:not([hidden])', { timeout: 3000 });
  assert.match(await viewer.textContent('#tag-watch'), /lost the tag/);
  assert.equal(await viewer.isVisible('#scrub'), false, 'the preview bar stays during the run');
  assert.equal(await viewer.evaluate(() => window.vlink.scene.ghost.visible), false, 'the ghost stays during the run');
  await shot(viewer, 'viewers-landscape-tag-lost-while-executing');

  // The run ends blind: aborted, and the card says how to bring the tag back.
  await phase(t2, 'aborted', 90000);
  assert.match((await tech.call('GET', '/api/state')).body.workflow.abort_reason, /tag in 0 frames/);
  await t2.waitForSelector('#tag-way-back');
  assert.match(await t2.textContent('#tag-way-back'), /trainer to uncover the camera/);
  assert.match(await t2.textContent('#tag-watch'), /does not see the tag/);
  // Measuring again is refused beside the button, with the same way back; nothing changes.
  await t2.click('#do-recover');
  await t2.waitForSelector('#action .refusal');
  assert.match(await t2.textContent('#action .refusal'), /Refused: .*in 0 frames.*Bring the tag back into the camera's view first/);
  const card = await t2.textContent('#action');
  assert.equal(card.split('ask a trainer').length - 1, 1, `the way back is said more than once: ${card}`);
  assert.equal(await tech.phase(), 'aborted');
  await shot(t2, 'viewers-portrait-blind-run-way-back');
  // The way back the card gives: uncovered, and (the arm stands where the camera cannot see the
  // tag: the end of this plan) reset to home with the fault staged again; then the angle is
  // measured again from the technician's tablet.
  ok(await train.call('POST', '/api/sim/camera', { covered: false }), 'uncover');
  ok(await train.call('POST', '/api/sim/reset'), 'reset');
  ok(await train.call('POST', '/api/faults', { joint: 4, kind: 'locked', angle_deg: 200 }), 'stage again');
  await waitPhase(tech, ['fault_suspected']);
  for (const [path, body] of [['/api/fault/confirm', { joint: 4 }], ['/api/calibration/hand-eye']]) ok(await tech.call('POST', path, body), path);
  await t2.waitForSelector('#tag-watch', { state: 'hidden', timeout: 3000 });
  await t2.click('#do-recover');
  await phase(t2, 'angle_recovered', 30000);
  for (const page of [viewer, t2]) assert.deepEqual(page.errors, [], 'console errors');
  assert.ok(t2.refusals.length >= 1, 'the refused recovery did not reach the server');
  const audit = (await tech.call('GET', '/api/audit')).body.entries.map((e) => e.action);
  for (const a of ['camera_covered', 'camera_uncovered']) assert.ok(audit.includes(a), `${a} not audited`);
  await viewer.context().close();
  await t2.context().close();
});
