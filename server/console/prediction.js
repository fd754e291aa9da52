// Live prediction strips (docs/prediction.md): per question, the live model's predicted rating
// and P(low) over the session's active time, the pauses marked, and at each prompt the answer
// (a filled dot) next to what the model predicted when it opened (a ring). Fed by the `predictions`
// field of the 10 Hz world snapshot; hidden in sessions without a model.

const S = 1e9;
const SVG = "http://www.w3.org/2000/svg";
const W = 720, H = 92, PAD_L = 34, PAD_R = 64, PAD_T = 8, PAD_B = 18;
const RATING = "#0a3d91", LOW = "#b3121b", PAUSE = "#8a8a84", ANSWER = "#0b6b2f";

function el(name, attrs = {}, text = null) {
  const node = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
  if (text !== null) node.textContent = text;
  return node;
}

export class PredictionStrip {
  constructor(container) {
    this.container = container;
    this.series = new Map(); // question -> Map(active ns -> { rating, p_low })
    this.snapshot = null;
    this.drawn = "";
  }

  update(predictions) {
    if (!predictions) {
      this.container.hidden = true;
      return;
    }
    this.container.hidden = false;
    this.snapshot = predictions;
    if (predictions.unavailable) { // rebuilt after a restart without its model: say why
      const key = `off|${predictions.unavailable}`;
      if (key !== this.drawn) {
        this.drawn = key;
        const body = this.container.querySelector(".prediction-body") || this.container;
        const off = document.createElement("p");
        off.className = "prediction-off";
        off.setAttribute("role", "status");
        off.textContent = `Live prediction is off for ${predictions.model}: ` +
          predictions.unavailable;
        body.replaceChildren(off);
      }
      return;
    }
    for (const question of predictions.questions) {
      if (!this.series.has(question)) this.series.set(question, new Map());
      const p = predictions.latest[question];
      if (p) this.series.get(question).set(p.window_active, { rating: p.rating, p_low: p.p_low });
    }
    const answered = predictions.prompts.filter((m) => Object.keys(m.answers).length).length;
    const key = [...this.series.values()].map((m) => m.size).join(",") +
      `|${predictions.prompts.length}|${answered}|${predictions.pauses.length}`;
    if (key !== this.drawn) {
      this.drawn = key;
      this.draw();
    }
  }

  draw() {
    const snap = this.snapshot;
    const body = this.container.querySelector(".prediction-body") || this.container;
    body.replaceChildren();
    let end = 10 * S;
    for (const m of this.series.values()) for (const t of m.keys()) end = Math.max(end, t);
    for (const mark of snap.prompts) end = Math.max(end, mark.active);
    const x = (t) => PAD_L + (W - PAD_L - PAD_R) * (t / end);
    const yRating = (r) => PAD_T + (H - PAD_T - PAD_B) * (5 - r) / 4;
    const yLow = (p) => PAD_T + (H - PAD_T - PAD_B) * (1 - p);
    for (const question of snap.questions) {
      const points = [...this.series.get(question).entries()].sort((a, b) => a[0] - b[0]);
      const latest = snap.latest[question];
      const svg = el("svg", { viewBox: `0 0 ${W} ${H}`, width: "100%", role: "img",
        class: "prediction-strip", "data-question": question, "data-points": points.length,
        "aria-label": `${question}: ${points.length} predictions` +
          (latest ? `, latest rating ${latest.rating}, P(low) ${latest.p_low.toFixed(2)}` : "") });
      for (const r of [1, 3, 5]) {
        svg.append(el("line", { x1: PAD_L, x2: W - PAD_R, y1: yRating(r), y2: yRating(r),
          stroke: "#e4e4df" }));
        svg.append(el("text", { x: PAD_L - 6, y: yRating(r) + 4, "text-anchor": "end",
          "font-size": 10, fill: RATING }, String(r)));
      }
      svg.append(el("text", { x: W - PAD_R + 4, y: yLow(1) + 8, "font-size": 10, fill: LOW }, "P(low) 1"));
      svg.append(el("text", { x: W - PAD_R + 4, y: yLow(0), "font-size": 10, fill: LOW }, "0"));
      for (const at of snap.pauses) {
        svg.append(el("line", { class: "pause", x1: x(at), x2: x(at), y1: PAD_T, y2: H - PAD_B,
          stroke: PAUSE, "stroke-dasharray": "3 3" }));
      }
      if (points.length) {
        svg.append(el("polyline", { class: "p-low", fill: "none", stroke: LOW, "stroke-width": 1.2,
          "stroke-opacity": 0.8,
          points: points.map(([t, p]) => `${x(t).toFixed(1)},${yLow(p.p_low).toFixed(1)}`).join(" ") }));
        svg.append(el("polyline", { class: "rating", fill: "none", stroke: RATING, "stroke-width": 2,
          points: points.map(([t, p]) => `${x(t).toFixed(1)},${yRating(p.rating).toFixed(1)}`).join(" ") }));
      }
      for (const mark of snap.prompts) {
        const predicted = mark.predicted[question];
        if (predicted) {
          svg.append(el("circle", { class: "predicted", cx: x(mark.active), cy: yRating(predicted.rating),
            r: 5, fill: "none", stroke: RATING, "stroke-width": 1.5 }));
        }
        const answer = mark.answers[question];
        if (answer !== undefined) {
          const dot = el("circle", { class: "answer", cx: x(mark.active), cy: yRating(answer), r: 4,
            fill: ANSWER });
          dot.append(el("title", {}, `${mark.prompt_id}: answered ${answer}` +
            (predicted ? `, predicted ${predicted.rating}` : "")));
          svg.append(dot);
        }
      }
      svg.append(el("text", { x: PAD_L, y: H - 4, "font-size": 10, fill: "#4a4a4a" }, "0 s"));
      svg.append(el("text", { x: W - PAD_R, y: H - 4, "font-size": 10, fill: "#4a4a4a",
        "text-anchor": "end" }, `${Math.round(end / S)} s active time`));
      const head = document.createElement("p");
      head.className = "prediction-head";
      head.textContent = latest
        ? `${question}: predicted ${latest.rating}, P(low) ${latest.p_low.toFixed(2)}`
        : `${question}: no prediction yet`;
      body.append(head, svg);
    }
  }
}
