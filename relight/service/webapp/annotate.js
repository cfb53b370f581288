// Annotating a photograph: zoom (wheel, + / -), pan (drag, or the arrow keys), sub-pixel
// points in the bundle's pixel convention (u right, v down, the upper-left pixel's centre at
// (0.5, 0.5): a point's coordinates are the photo's continuous coordinates, so zooming in
// places a click to a fraction of a pixel). The tools make what docs/scene-bundle.md says:
//   shadow line   a shadow corner, then the corner that casts it
//   shadow plane  two points on a shadow edge, then two on the edge that casts it
//   reflectance   a polygon (Enter or "Close polygon" ends it) and its RGB
//   scale         two points and the distance between them in metres
// A point on the geometry is written {"view": NAME, "pixel": [u, v]}: the surface point that
// pixel's ray meets first.

const STEPS = {
  line: ["Click the shadow corner.", "Now click the corner that casts it."],
  plane: ["Click a point on a shadow edge.", "Click a second point on that shadow edge.",
    "Click a point on the edge that casts it.", "Click a second point on the casting edge."],
  polygon: ["Click the polygon's corners; Enter (or Close polygon) ends it."],
  scale: ["Click the first of two points a known distance apart.", "Click the second point."],
  pan: ["Drag to pan; wheel or + / - to zoom."],
};
const COLOURS = { line: "#ffeb3b", plane: "#00e5ff", polygon: "#76ff03", scale: "#ff80ab" };
const round3 = (x) => Math.round(x * 1000) / 1000;

export class Annotator {
  /** canvas: the drawing surface; onChange(): called whenever the annotations change. */
  constructor(canvas, onChange) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.onChange = onChange;
    this.image = null;
    this.view = "";
    this.zoom = 1;
    this.origin = [0, 0]; // the photo coordinate at the canvas's upper-left corner
    this.tool = "line";
    this.pending = [];
    this.items = []; // {kind, points: [[u, v]...], rgb?, distance_m?, error?}
    this.cursor = null; // keyboard cursor, photo coordinates
    this.fitted = null; // {light: [u, v] | null, residuals: {lines: [m], planes: [m]}} once fitted
    this._wire();
  }

  /** Show `image` (an HTMLImageElement) of view `view`, fitted to the canvas. */
  load(image, view) {
    this.image = image;
    this.view = view;
    this.items = [];
    this.fitted = null;
    this.pending = [];
    this.resize();
    this.fit();
  }

  resize() {
    const rect = this.canvas.getBoundingClientRect();
    this.canvas.width = Math.max(1, Math.round(rect.width));
    this.canvas.height = Math.max(1, Math.round(rect.height));
    this.draw();
  }

  fit() {
    if (!this.image) return;
    const { width, height } = this.canvas;
    this.zoom = Math.min(width / this.image.naturalWidth, height / this.image.naturalHeight);
    this.origin = [
      (this.image.naturalWidth - width / this.zoom) / 2,
      (this.image.naturalHeight - height / this.zoom) / 2,
    ];
    this.draw();
  }

  /** Zoom by `factor` keeping photo point `at` ([u, v]) where it is on the canvas. */
  zoomBy(factor, at) {
    const centre = at || this.toPhoto(this.canvas.width / 2, this.canvas.height / 2);
    const [sx, sy] = this.toCanvas(centre);
    this.zoom = Math.min(64, Math.max(0.05, this.zoom * factor));
    this.origin = [centre[0] - sx / this.zoom, centre[1] - sy / this.zoom];
    this.draw();
  }

  /** Centre the canvas on photo point `at` at magnification `zoom` (canvas px per photo px). */
  centreOn(at, zoom) {
    this.zoom = zoom;
    this.origin = [at[0] - this.canvas.width / 2 / zoom, at[1] - this.canvas.height / 2 / zoom];
    this.draw();
  }

  toPhoto(x, y) {
    return [this.origin[0] + x / this.zoom, this.origin[1] + y / this.zoom];
  }

  toCanvas([u, v]) {
    return [(u - this.origin[0]) * this.zoom, (v - this.origin[1]) * this.zoom];
  }

  setTool(tool) {
    this.tool = tool;
    this.pending = [];
    this.onChange();
    this.draw();
  }

  instruction() {
    const steps = STEPS[this.tool];
    return steps[Math.min(this.pending.length, steps.length - 1)];
  }

  /** Place a point (photo coordinates) with the current tool. */
  place(point) {
    if (this.tool === "pan" || !this.image) return;
    this.pending.push([round3(point[0]), round3(point[1])]);
    const need = { line: 2, plane: 4, scale: 2 }[this.tool];
    if (need && this.pending.length === need) this._finish();
    this.onChange();
    this.draw();
  }

  closePolygon(rgb) {
    if (this.tool !== "polygon" || this.pending.length < 3) return false;
    this.items = this.items.filter((it) => it.kind !== "polygon"); // one known reflectance
    this.items.push({ kind: "polygon", points: this.pending, rgb });
    this.pending = [];
    this.onChange();
    this.draw();
    return true;
  }

  _finish() {
    const item = { kind: this.tool, points: this.pending };
    if (this.tool === "scale") {
      item.distance_m = this.scaleDistance ? this.scaleDistance() : 1;
      this.items = this.items.filter((it) => it.kind !== "scale");
    }
    this.items.push(item);
    this.pending = [];
  }

  remove(index) {
    this.items.splice(index, 1);
    this.onChange();
    this.draw();
  }

  /** The index among items of the `n`-th annotation of `kind`. */
  indexOf(kind, n) {
    let seen = -1;
    return this.items.findIndex((it) => it.kind === kind && ++seen === n);
  }

  /** The manifest with these annotations in place of the ones it had (docs/scene-bundle.md). */
  apply(manifest) {
    const out = JSON.parse(JSON.stringify(manifest));
    const at = (p) => ({ view: this.view, pixel: p });
    const lines = this.items.filter((it) => it.kind === "line");
    const planes = this.items.filter((it) => it.kind === "plane");
    if (lines.length || planes.length) {
      out.light = out.light || {};
      delete out.light.position; // fitted from the clicks
      out.light.shadow_lines = lines.map((it) => ({ view: this.view, shadow_pixel: it.points[0], vertex: at(it.points[1]) }));
      out.light.shadow_planes = planes.map((it) => ({
        view: this.view, shadow_pixels: [it.points[0], it.points[1]], edge: [at(it.points[2]), at(it.points[3])],
      }));
    }
    const polygon = this.items.find((it) => it.kind === "polygon");
    if (polygon) out.known_reflectance = { view: this.view, pixels: polygon.points, rgb: polygon.rgb };
    const scale = this.items.find((it) => it.kind === "scale");
    if (scale) out.scale = { distance_m: scale.distance_m, between: scale.points.map(at) };
    return out;
  }

  /**
   * Attach the API's problems to the annotations they concern; returns the problems that
   * concern none. A problem's `where` names the manifest key, e.g. light.shadow_lines[1].vertex.
   */
  attachProblems(problems) {
    for (const it of this.items) delete it.error;
    const rest = [];
    for (const problem of problems) {
      const text = `${problem.where} ${problem.message}`;
      let index = -1;
      let m;
      if ((m = /shadow_lines\[(\d+)\]|shadow_lines\.(\d+)/.exec(text))) index = this.indexOf("line", +(m[1] ?? m[2]));
      else if ((m = /shadow_planes\[(\d+)\]|shadow_planes\.(\d+)/.exec(text))) index = this.indexOf("plane", +(m[1] ?? m[2]));
      else if (/known_reflectance/.test(text)) index = this.indexOf("polygon", 0);
      else if (/\bscale\b/.test(text)) index = this.indexOf("scale", 0);
      if (index >= 0) this.items[index].error = [this.items[index].error, problem.message].filter(Boolean).join("; ");
      else rest.push(problem);
    }
    this.onChange();
    this.draw();
    return rest;
  }

  draw() {
    const { ctx, canvas } = this;
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.fillStyle = "#333";
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    if (!this.image) return;
    ctx.imageSmoothingEnabled = this.zoom < 2; // past 2x, show the photo's pixels
    ctx.setTransform(this.zoom, 0, 0, this.zoom, -this.origin[0] * this.zoom, -this.origin[1] * this.zoom);
    ctx.drawImage(this.image, 0, 0);
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    this.items.forEach((it, i) => this._drawItem(it, it.error ? "#ff1744" : COLOURS[it.kind], this._label(it, i)));
    if (this.fitted && this.fitted.light) this._drawLight(this.fitted.light);
    if (this.pending.length) this._drawItem({ kind: this.tool, points: this.pending }, "#fff", "");
    if (this.cursor) {
      const [x, y] = this.toCanvas(this.cursor);
      ctx.strokeStyle = "#fff";
      ctx.lineWidth = 1;
      ctx.beginPath();
      ctx.moveTo(x - 10, y); ctx.lineTo(x + 10, y); ctx.moveTo(x, y - 10); ctx.lineTo(x, y + 10);
      ctx.stroke();
    }
  }

  /** The residual (metres) of the n-th line or plane of the fit, if known. */
  residual(it) {
    if (!this.fitted || (it.kind !== "line" && it.kind !== "plane")) return null;
    const same = this.items.filter((x) => x.kind === it.kind);
    const list = (this.fitted.residuals || {})[it.kind === "line" ? "lines" : "planes"] || [];
    const r = list[same.indexOf(it)];
    return typeof r === "number" ? r : null;
  }

  _label(it, i) {
    const r = this.residual(it);
    return r === null ? String(i + 1) : `${i + 1}: ${(Math.abs(r) * 1000).toFixed(0)} mm`;
  }

  /** The fitted light: a star at its pixel, or at the edge it lies beyond, with an arrow. */
  _drawLight([u, v]) {
    const { ctx, canvas } = this;
    let [x, y] = this.toCanvas([u, v]);
    const inside = x >= 0 && y >= 0 && x <= canvas.width && y <= canvas.height;
    x = Math.min(canvas.width - 12, Math.max(12, x));
    y = Math.min(canvas.height - 12, Math.max(12, y));
    ctx.fillStyle = "#ffd600";
    ctx.strokeStyle = "#000";
    ctx.beginPath();
    for (let k = 0; k < 10; k++) {
      const r = k % 2 ? 4 : 10;
      const a = (Math.PI * k) / 5 - Math.PI / 2;
      ctx.lineTo(x + r * Math.cos(a), y + r * Math.sin(a));
    }
    ctx.closePath();
    ctx.fill();
    ctx.stroke();
    ctx.font = "bold 13px system-ui, sans-serif";
    ctx.fillStyle = "#ffd600";
    const text = inside ? "light" : `light (beyond the photo, at ${u.toFixed(0)}, ${v.toFixed(0)})`;
    ctx.fillText(text, Math.min(x + 12, canvas.width - ctx.measureText(text).width - 2), y + (y < 30 ? 16 : -8));
  }

  _drawItem(it, colour, label) {
    const { ctx } = this;
    const pts = it.points.map((p) => this.toCanvas(p));
    ctx.strokeStyle = colour;
    ctx.fillStyle = colour;
    ctx.lineWidth = 2;
    ctx.setLineDash(it.kind === "plane" || it.kind === "line" ? [] : [6, 4]);
    const segment = (a, b) => { if (a && b) { ctx.beginPath(); ctx.moveTo(...a); ctx.lineTo(...b); ctx.stroke(); } };
    if (it.kind === "line") segment(pts[0], pts[1]);
    else if (it.kind === "plane") { segment(pts[0], pts[1]); segment(pts[2], pts[3]); ctx.setLineDash([3, 3]); segment(pts[0], pts[2]); }
    else if (it.kind === "scale") segment(pts[0], pts[1]);
    else if (pts.length > 1) {
      ctx.beginPath();
      ctx.moveTo(...pts[0]);
      for (const p of pts.slice(1)) ctx.lineTo(...p);
      if (it.rgb) ctx.closePath();
      ctx.stroke();
    }
    ctx.setLineDash([]);
    pts.forEach(([x, y], j) => {
      ctx.beginPath();
      ctx.arc(x, y, j === 0 ? 4 : 3, 0, 2 * Math.PI);
      ctx.fill();
    });
    if (label && pts.length) {
      ctx.font = "bold 14px system-ui, sans-serif";
      ctx.fillText(label, pts[0][0] + 6, pts[0][1] - 6);
    }
  }

  _wire() {
    const c = this.canvas;
    let drag = null;
    c.addEventListener("pointerdown", (e) => {
      drag = { x: e.offsetX, y: e.offsetY, origin: [...this.origin], moved: false };
      c.setPointerCapture(e.pointerId);
    });
    c.addEventListener("pointermove", (e) => {
      if (!drag) return;
      const dx = e.offsetX - drag.x;
      const dy = e.offsetY - drag.y;
      if (Math.hypot(dx, dy) > 4 || this.tool === "pan") drag.moved = true;
      if (drag.moved) {
        this.origin = [drag.origin[0] - dx / this.zoom, drag.origin[1] - dy / this.zoom];
        this.draw();
      }
    });
    c.addEventListener("pointerup", (e) => {
      if (drag && !drag.moved) this.place(this.toPhoto(e.offsetX, e.offsetY));
      drag = null;
    });
    c.addEventListener("wheel", (e) => {
      e.preventDefault();
      this.zoomBy(e.deltaY < 0 ? 1.25 : 0.8, this.toPhoto(e.offsetX, e.offsetY));
    }, { passive: false });
    c.addEventListener("keydown", (e) => this._key(e));
    c.addEventListener("blur", () => { this.cursor = null; this.draw(); });
  }

  _key(e) {
    if (!this.image) return;
    const step = (e.shiftKey ? 10 : 1) / this.zoom;
    const moves = { ArrowLeft: [-step, 0], ArrowRight: [step, 0], ArrowUp: [0, -step], ArrowDown: [0, step] };
    if (!this.cursor) this.cursor = this.toPhoto(this.canvas.width / 2, this.canvas.height / 2);
    if (moves[e.key]) {
      this.cursor = [this.cursor[0] + moves[e.key][0], this.cursor[1] + moves[e.key][1]];
      const [x, y] = this.toCanvas(this.cursor);
      if (x < 0 || y < 0 || x > this.canvas.width || y > this.canvas.height) this.centreOn(this.cursor, this.zoom);
    } else if (e.key === "+" || e.key === "=") this.zoomBy(1.25, this.cursor);
    else if (e.key === "-") this.zoomBy(0.8, this.cursor);
    else if (e.key === " ") this.place(this.cursor);
    else if (e.key === "Enter" && this.tool === "polygon" && this.onEnter) this.onEnter();
    else if (e.key === "Escape") { this.pending = []; this.onChange(); }
    else return;
    e.preventDefault();
    this.draw();
  }
}
