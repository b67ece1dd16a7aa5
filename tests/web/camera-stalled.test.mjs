// A camera that stops (a real one unplugged, its ROS topic gone quiet) is said so on the card,
// not taken for one that still sees the tag: the state document's `camera.frame_age_secs` over
// 1 s, or `camera.frames` 0 before any frame, shows #tag-watch with that, and it goes once
// frames come again.
//
// The simulated camera never stops (nothing in the server stops it), and the server's side is
// tested against a real ROS camera that goes quiet (tests/ros: test_12, the age, the refusals).
// So this test passes the real server's /ws/state through Playwright's WebSocket route and,
// while `stalled` is set, rewrites the document's camera as the server says a stopped one: what
// is tested is the page.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { openAs, rewriteStateStream, shot, useCell } from './harness.mjs';

const cell = useCell();

test('a camera that stops is said so on the card, and the warning goes when frames come again', async () => {
  const { url } = cell.server;
  const page = await openAs(cell.browser, url, 'tech', { width: 390, height: 844 });
  const camera = { rewrite: null };
  await rewriteStateStream(page, (doc) => (camera.rewrite ? { ...doc, camera: { ...doc.camera, ...camera.rewrite } } : null));
  await page.waitForFunction(() => window.vlink.S.state?.camera?.tag_in_view === true);
  // The healthy arm's card, where the calibration run is offered: no warning while frames come.
  await page.waitForFunction(() => window.vlink.S.state.workflow.phase === 'normal');
  assert.equal(await page.isVisible('#tag-watch'), false, 'a warning with the camera working');
  // The frames stop: the last one 3.2 s old (it showed the tag).
  camera.rewrite = { frame_age_secs: 3.2, tag_in_view: false, frames_without_tag: 0 };
  await page.waitForSelector('#tag-watch:not([hidden])', { timeout: 3000 });
  assert.equal(await page.textContent('#tag-watch'),
    'The camera has given no frame for 3.2 s: check that it is connected and running.');
  const box = await page.locator('#tag-watch').boundingBox();
  assert.ok(box && box.y >= 0 && box.y + box.height <= 844, `the warning is off the phone's screen: ${JSON.stringify(box)}`);
  await shot(page, 'camera-stalled-phone');
  // A camera that has given no frame at all.
  camera.rewrite = { frames: 0, frame_age_secs: null, tag_in_view: false, frames_without_tag: 0 };
  await page.waitForFunction(() => /no frame yet/.test(document.querySelector('#tag-watch')?.textContent ?? ''), null, { timeout: 3000 });
  assert.equal(await page.textContent('#tag-watch'),
    'The camera has given no frame yet: check that it is connected and running.');
  // Frames again: the warning goes.
  camera.rewrite = null;
  await page.waitForSelector('#tag-watch', { state: 'hidden', timeout: 3000 });
  // Under a second is not a stop (a slow frame on a loaded machine).
  camera.rewrite = { frame_age_secs: 0.8 };
  await page.waitForTimeout(500);
  assert.equal(await page.isVisible('#tag-watch'), false, 'a warning for a frame 0.8 s old');
  // On the healthy arm's card a tag out of view is the arm's usual work, not a warning.
  camera.rewrite = { frames_without_tag: 40, tag_in_view: false };
  await page.waitForFunction(() => window.vlink.S.state.camera.frames_without_tag === 40);
  await page.waitForTimeout(300);
  assert.equal(await page.isVisible('#tag-watch'), false, 'a lost-tag warning on the healthy arm\'s card');
  assert.deepEqual(page.errors, [], 'console errors');
  await page.context().close();
});
