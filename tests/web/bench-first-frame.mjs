// `npm run bench` in web/ (or `node tests/web/bench-first-frame.mjs`): the console's timing
// figures in headless Chromium against the real server on this machine. Not a test: it prints
// figures for docs/BENCHMARKS.md.
//  - first camera frame drawn, ms from the start of the page load (logged in), over 10 loads;
//  - at 1024x768 over 10 s: camera frames drawn per second, frames dropped (received but
//    replaced before decoding), frame age at draw (p50, p95), the page's animation-frame rate.
import { launch, PASSWORD, startServer } from './harness.mjs';

const server = await startServer({ timeScale: 1 });
const browser = await launch();
try {
  const context = await browser.newContext({ viewport: { width: 1024, height: 768 }, hasTouch: true });
  const login = await context.request.post(`${server.url}/api/session`, { data: { user: 'view', password: PASSWORD } });
  if (!login.ok()) throw new Error(`login: ${login.status()}`);
  const firsts = [];
  for (let i = 0; i < 10; i++) {
    const page = await context.newPage();
    await page.goto(server.url);
    await page.waitForFunction(() => window.vlink?.camera?.stats.drawn > 0, null, { timeout: 10000 });
    firsts.push(await page.evaluate(() => window.vlink.camera.stats.firstFrameSinceLoadMs));
    await page.close();
  }
  firsts.sort((a, b) => a - b);
  const page = await context.newPage();
  await page.goto(server.url);
  await page.waitForFunction(() => window.vlink?.camera?.stats.drawn > 0);
  const secs = 10;
  const r = await page.evaluate(async (s) => {
    const st = window.vlink.camera.stats;
    const d0 = st.drawn;
    const f0 = st.frames;
    st.ages = [];
    let raf = 0;
    let on = true;
    const tick = () => {
      raf += 1;
      if (on) requestAnimationFrame(tick);
    };
    requestAnimationFrame(tick);
    await new Promise((ok) => setTimeout(ok, s * 1000));
    on = false;
    const ages = [...st.ages].sort((a, b) => a - b);
    return {
      drawn_per_s: (st.drawn - d0) / s,
      received_per_s: (st.frames - f0) / s,
      raf_per_s: raf / s,
      age_p50_ms: ages[Math.floor(ages.length * 0.5)],
      age_p95_ms: ages[Math.floor(ages.length * 0.95)],
      state_messages: window.vlink.stats.stateMessages,
    };
  }, secs);
  const out = {
    first_frame_ms: { min: firsts[0], median: firsts[5], max: firsts[9] },
    viewport: '1024x768',
    ...r,
  };
  console.log(JSON.stringify(out, null, 1));
} finally {
  await browser.close();
  server.stop();
}
