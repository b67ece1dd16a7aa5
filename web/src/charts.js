// Small line charts (uPlot): the recovered angle converging (the paper's Fig. 4), the adapted
// plan's joint curves (Fig. 8) and the tool's roll/pitch/yaw (Fig. 9).

import uPlot from 'uplot';

const JOINT_COLOURS = ['#e03131', '#f08c00', '#2f9e44', '#1971c2', '#7048e8', '#c2255c'];

function width(el) {
  return Math.max(260, Math.floor(el.clientWidth || el.parentElement?.clientWidth || 320));
}

/** Replaces whatever chart `el` holds. `series`: [{label, stroke, dash?}], data: [xs, ...ys]. */
export function lineChart(el, { xLabel, yLabel, series, data, height = 200 }) {
  el.__chart?.destroy();
  el.replaceChildren();
  const opts = {
    width: width(el),
    height,
    scales: { x: { time: false } },
    axes: [{ label: xLabel }, { label: yLabel }],
    series: [{ label: xLabel }, ...series.map((s) => ({ label: s.label, stroke: s.stroke, width: 2, dash: s.dash }))],
    legend: { live: false },
  };
  el.__chart = new uPlot(opts, data, el);
  return el.__chart;
}

/** The recovery's estimate after each batch of frames, with its 95 % interval. */
export function recoveryChart(el, history) {
  const xs = history.map((h) => h.frames);
  const est = history.map((h) => h.angle_deg);
  return lineChart(el, {
    xLabel: 'frames',
    yLabel: 'angle (deg)',
    series: [
      { label: 'estimate', stroke: '#1c7ed6' },
      { label: '95 % low', stroke: '#94a3b8', dash: [5, 4] },
      { label: '95 % high', stroke: '#94a3b8', dash: [5, 4] },
    ],
    data: [xs, est, history.map((h) => h.angle_deg - h.ci95_deg), history.map((h) => h.angle_deg + h.ci95_deg)],
    height: 180,
  });
}

/** The adapted plan's commanded joints over time. */
export function jointsChart(el, plan) {
  const wps = plan.waypoints;
  return lineChart(el, {
    xLabel: 't (s)',
    yLabel: 'joint (deg)',
    series: JOINT_COLOURS.map((c, i) => ({ label: `q${i + 1}`, stroke: c })),
    data: [wps.map((w) => w.t_secs), ...JOINT_COLOURS.map((_, i) => wps.map((w) => w.q_deg[i]))],
  });
}

/**
 * An angle series (deg) without its jumps at +-180: each sample is taken on the turn nearest the
 * one before, so a roll about 180 deg draws as the smooth curve it is, not a square wave.
 * Nulls are kept (and do not reset the turn).
 */
export function unwrapDeg(series) {
  let last = null;
  return series.map((v) => {
    if (v === null || v === undefined || !Number.isFinite(v)) return null;
    if (last === null) {
      last = v;
      return v;
    }
    const u = v + 360 * Math.round((last - v) / 360);
    last = u;
    return u;
  });
}

/** The tool's roll, pitch, yaw along the adapted (solid) and unadapted (dashed) plans. */
export function rpyChart(el, adapted, unadapted) {
  const wa = adapted.waypoints;
  const wu = unadapted?.waypoints || [];
  // The unadapted plan is sampled at the adapted plan's times (nearest earlier waypoint).
  const at = (wps, t, k) => {
    let best = null;
    for (const w of wps) {
      if (w.t_secs <= t + 1e-9) best = w;
      else break;
    }
    return best ? best.tool_rpy_deg[k] : null;
  };
  const names = ['roll', 'pitch', 'yaw'];
  const colours = ['#e03131', '#2f9e44', '#1971c2'];
  const series = [];
  const data = [wa.map((w) => w.t_secs)];
  names.forEach((n, k) => {
    series.push({ label: `${n} adapted`, stroke: colours[k] });
    data.push(unwrapDeg(wa.map((w) => w.tool_rpy_deg[k])));
  });
  if (wu.length) {
    names.forEach((n, k) => {
      series.push({ label: `${n} unadapted`, stroke: colours[k], dash: [6, 4] });
      // Unwrapped onto the adapted curve's turn at the start, so the two are comparable.
      const u = unwrapDeg(wa.map((w) => at(wu, w.t_secs, k)));
      const a0 = data[1 + k][0];
      const u0 = u.find((x) => x !== null);
      const shift = a0 === null || a0 === undefined || u0 === undefined ? 0 : 360 * Math.round((a0 - u0) / 360);
      data.push(u.map((x) => (x === null ? null : x + shift)));
    });
  }
  return lineChart(el, { xLabel: 't (s)', yLabel: 'deg', series, data });
}
