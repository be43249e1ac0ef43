// Learning curves drawn with uPlot (vendored, see vendor/uplot/README.md): one job's returns,
// moving average, evaluations with ±std bars and the optional human line, or several jobs'
// moving averages on one chart. Data arrive one episode at a time; redraws are batched, at
// most one per MIN_REDRAW_MS and per animation frame, so a long history streamed at once
// costs one draw and a live job (an episode every few tens of milliseconds) a few a second.

/** The least time between two redraws of a chart: faster is not seen, and each redraw of a
 * long curve costs the browser's CPU, which is the server's when both share a machine. */
const MIN_REDRAW_MS = 250;

const COLOURS = { raw: "#9db8e0", average: "#1946aa", evaluation: "#e8730c", human: "#c8283c" };
/** Distinct colours for compared jobs. */
export const PALETTE = ["#1946aa", "#e8730c", "#2a9d4b", "#c8283c", "#7b4bb7", "#0f8c9c", "#a8641b", "#d14f9b"];

/** Trailing mean over the last `window` finite values, as the PNG curve draws it. */
export function movingAverage(values, window) {
  const out = new Array(values.length);
  let sum = 0;
  let count = 0;
  for (let i = 0; i < values.length; i++) {
    const v = values[i];
    if (Number.isFinite(v)) { sum += v; count++; }
    const old = values[i - window];
    if (i >= window && Number.isFinite(old)) { sum -= old; count--; }
    out[i] = count ? sum / count : null;
  }
  return out;
}

function axes() {
  const grid = { stroke: "#e8e8ee", width: 1 };
  return [
    // Episodes are whole numbers: no tick between two of them.
    { label: "episode", grid, ticks: grid, incrs: [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000] },
    { label: "return", grid, ticks: grid, size: 60 },
  ];
}

/** Keeps the chart as wide as its box. */
function fitWidth(plot, el) {
  const observer = new ResizeObserver(() => plot.setSize({ width: el.clientWidth, height: plot.height }));
  observer.observe(el);
  return observer;
}

/** Draws each evaluation's ±std as a vertical bar with caps. */
function errorBars(curve) {
  return (u) => {
    const { ctx } = u;
    ctx.save();
    ctx.strokeStyle = COLOURS.evaluation;
    ctx.lineWidth = 1.5 * devicePixelRatio;
    const cap = 4 * devicePixelRatio;
    for (const [episode, s] of curve.evaluations) {
      const x = u.valToPos(episode, "x", true);
      const top = u.valToPos(s.mean + s.std, "y", true);
      const bottom = u.valToPos(s.mean - s.std, "y", true);
      ctx.beginPath();
      ctx.moveTo(x, top); ctx.lineTo(x, bottom);
      ctx.moveTo(x - cap, top); ctx.lineTo(x + cap, top);
      ctx.moveTo(x - cap, bottom); ctx.lineTo(x + cap, bottom);
      ctx.stroke();
    }
    ctx.restore();
  };
}

/** One job's learning curve, fed with episode and evaluation records as they come. */
export class LearningCurve {
  constructor(el, { window, human }) {
    this.el = el;
    this.window = window;
    this.human = human;
    this.returns = [];
    this.evaluations = new Map();
    this.pending = false;
    const series = [
      {},
      { label: "return", stroke: COLOURS.raw, width: 1, points: { show: false } },
      { label: `moving average (${window})`, stroke: COLOURS.average, width: 2.5, points: { show: false } },
      { label: "evaluation mean", stroke: COLOURS.evaluation, width: 1.5, spanGaps: true,
        points: { show: true, size: 7, fill: COLOURS.evaluation } },
      { label: `human ${human}`, stroke: COLOURS.human, width: 1.5, dash: [8, 5], show: false,
        points: { show: false } },
    ];
    const options = {
      width: el.clientWidth || 800, height: 340, series, axes: axes(),
      scales: { x: { time: false }, y: { range: (u, min, max) => this.range(min, max) } },
      hooks: { draw: [errorBars(this)] },
      legend: { live: true },
    };
    this.plot = new uPlot(options, this.data(), el);
    this.observer = fitWidth(this.plot, el);
  }

  /** The y range: the drawn series and the error bars, with a little room. */
  range(min, max) {
    let lo = min ?? 0;
    let hi = max ?? 1;
    for (const s of this.evaluations.values()) {
      lo = Math.min(lo, s.mean - s.std);
      hi = Math.max(hi, s.mean + s.std);
    }
    const pad = (hi - lo) * 0.05 || 1;
    return [lo - pad, hi + pad];
  }

  /** Shows or hides the human line. */
  showHuman(show) {
    this.plot.setSeries(4, { show });
  }

  /** An episode record (`episode` is 0-based; it is drawn at episodes done, `episode + 1`). */
  addEpisode(record) {
    this.returns[record.episode] = record.episodic_return;
    this.schedule();
  }

  /** An evaluation record, drawn at the episodes done when it ran. */
  addEvaluation(record) {
    this.evaluations.set(record.episode, record.summary);
    this.schedule();
  }

  schedule() {
    if (this.pending) return;
    this.pending = true;
    const wait = Math.max(0, (this.drawnAt ?? -Infinity) + MIN_REDRAW_MS - performance.now());
    setTimeout(() => requestAnimationFrame(() => {
      this.pending = false;
      this.drawnAt = performance.now();
      this.plot.setData(this.data());
      this.el.dataset.episodes = String(this.returns.length);
      this.el.dataset.evaluations = String(this.evaluations.size);
    }), wait);
  }

  data() {
    const last = Math.max(this.returns.length, ...this.evaluations.keys());
    const xs = Array.from({ length: last }, (_, i) => i + 1);
    const returns = xs.map((x) => this.returns[x - 1] ?? null);
    const evaluation = xs.map((x) => this.evaluations.get(x)?.mean ?? null);
    return [xs, returns, movingAverage(returns, this.window), evaluation, xs.map(() => this.human)];
  }

  destroy() {
    this.observer.disconnect();
    this.plot.destroy();
  }
}

/** Several jobs' moving averages on one chart; `runs` are {label, returns}. */
export function compareChart(el, runs, window) {
  const length = Math.max(0, ...runs.map((r) => r.returns.length));
  const xs = Array.from({ length }, (_, i) => i + 1);
  const series = [{}, ...runs.map((run, i) => ({
    label: run.label, stroke: PALETTE[i % PALETTE.length], width: 2, points: { show: false },
  }))];
  const data = [xs, ...runs.map((run) => movingAverage(xs.map((x) => run.returns[x - 1] ?? null), window))];
  const plot = new uPlot({ width: el.clientWidth || 800, height: 380, series, axes: axes(),
    scales: { x: { time: false } } }, data, el);
  el.dataset.series = String(runs.length);
  return fitWidth(plot, el);
}
