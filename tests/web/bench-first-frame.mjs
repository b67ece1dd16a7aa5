// `npm run bench` in web/ (or `node tests/web/bench-first-frame.mjs`): the console's timing
// figures in headless Chromium against the real server on this machine. Not a test: it prints
// figures for docs/BENCHMARKS.md.
//  - first camera frame drawn, ms from the start of the page load (logged in), over 10 loads;
//  - at 1024x768 over 10 s, with the arm still and then while a plan executes: camera frames
//    received and drawn per second (the difference was replaced by a newer frame before decoding),
//    frame age at draw (p50, p95), the page's animation-frame rate, 3D renders per second.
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
  const still = await measure(page, secs);
  // The same while the arm moves: joint 4 locked at 200 deg, its plan executing (through the API).
  await executeAPlan(server.url);
  await page.waitForFunction(() => window.vlink.S.state?.workflow?.phase === 'executing');
  const moving = await measure(page, secs);
  const out = {
    first_frame_ms: { min: firsts[0], median: firsts[5], max: firsts[9] },
    viewport: '1024x768',
    still,
    moving,
  };
  console.log(JSON.stringify(out, null, 1));
} finally {
  await browser.close();
  server.stop();
}

async function executeAPlan(url) {
  const token = async (user) => (await (await fetch(`${url}/api/session`, { method: 'POST', headers: { 'Content-Type': 'application/json' },
    body: JSON.stringify({ user, password: PASSWORD }) })).json()).token;
  const [tech, train] = [await token('tech'), await token('train')];
  const call = async (t, path, body, method = 'POST') => {
    const r = await fetch(`${url}${path}`, { method, headers: { Authorization: `Bearer ${t}`, 'Content-Type': 'application/json' }, body: body && JSON.stringify(body) });
    const v = await r.json().catch(() => null);
    if (!r.ok) throw new Error(`${path}: ${r.status} ${JSON.stringify(v)}`);
    return v;
  };
  const phase = async (want) => {
    for (let i = 0; i < 200; i++) {
      const st = await call(tech, '/api/state', undefined, 'GET');
      if (st.workflow.phase === want) return st;
      await new Promise((ok) => setTimeout(ok, 50));
    }
    throw new Error(`no ${want}`);
  };
  await call(tech, '/api/calibration/hand-eye', {});
  await call(train, '/api/faults', { joint: 4, kind: 'locked', angle_deg: 200 });
  await phase('fault_suspected');
  await call(tech, '/api/fault/confirm', { joint: 4 });
  await call(tech, '/api/calibration/hand-eye', {});
  await call(tech, '/api/recovery', {});
  await call(tech, '/api/recovery/accept', {});
  const plan = await call(tech, '/api/plans', { task: 'pick_and_place', pick_m: [0.16, -0.25, 0.02], place_m: [-0.16, -0.5, 0.03], speed_scale: 0.1 });
  await call(tech, `/api/plans/${plan.id}/approve`, { hash: plan.hash });
  await call(tech, `/api/plans/${plan.id}/execute`, {});
}

async function measure(page, secs) {
  return page.evaluate(async (s) => {
    const st = window.vlink.camera.stats;
    const d0 = st.drawn;
    const r0 = window.vlink.scene.renders;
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
      renders_3d_per_s: (window.vlink.scene.renders - r0) / s,
      min_interval_ms: window.vlink.scene.minIntervalMs,
    };
  }, secs);
}
