// The goniometric as a polar plot (SVG), the way photometric reports draw IES type C data:
// the angle from the nadir gamma around the centre, the C = 0/180 plane to the right/left
// and C = 90/270 likewise in a second colour, radius = intensity / its maximum. Every dot is
// a direction the inverse radiosity measured; the shaded sector is what no sample saw, where
// the IES file's values are extrapolated.

const NS = "http://www.w3.org/2000/svg";

function el(name, attrs, text) {
  const node = document.createElementNS(NS, name);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (text) node.textContent = text;
  return node;
}

/** gamma (deg from the nadir) and C (deg) of a world direction, in the luminaire frame. */
export function gammaC(direction, frame) {
  const [x, y, z] = frame.map((row) => row[0] * direction[0] + row[1] * direction[1] + row[2] * direction[2]);
  const gamma = (Math.acos(Math.max(-1, Math.min(1, -z))) * 180) / Math.PI;
  const c = ((Math.atan2(y, x) * 180) / Math.PI + 360) % 360;
  return [gamma, c];
}

/** An SVG element plotting light.json's samples in its luminaire frame. */
export function polarPlot(light, size = 320) {
  const svg = el("svg", { viewBox: `0 0 ${size} ${size}`, width: "100%", role: "img",
    "aria-label": "Goniometric polar plot: intensity against the angle from the nadir, C-planes 0/180 and 90/270" });
  const r0 = size * 0.42;
  const cx = size / 2;
  const cy = size * 0.08; // the light at the top, the nadir straight down
  const mean = (rgb) => (rgb[0] + rgb[1] + rgb[2]) / 3;
  const max = Math.max(...light.samples.map((s) => mean(s.intensity)), 1e-12);
  const points = light.samples.map((s) => [...gammaC(s.direction, light.frame), mean(s.intensity) / max]);
  const measuredMax = Math.max(...points.map((p) => p[0]));
  // extrapolated sector: past the largest gamma any sample has
  const sector = (g0, g1, side) => {
    const a = (g) => [cx + side * r0 * Math.sin((g * Math.PI) / 180), cy + r0 * Math.cos((g * Math.PI) / 180)];
    const [x0, y0] = a(g0);
    const [x1, y1] = a(g1);
    return `M ${cx} ${cy} L ${x0} ${y0} A ${r0} ${r0} 0 0 ${side > 0 ? 0 : 1} ${x1} ${y1} Z`;
  };
  for (const side of [1, -1]) {
    svg.append(el("path", { d: sector(measuredMax, 180, side), fill: "#eee", stroke: "none" }));
  }
  for (const f of [0.25, 0.5, 0.75, 1]) {
    svg.append(el("path", { d: `M ${cx - r0 * f} ${cy} A ${r0 * f} ${r0 * f} 0 0 0 ${cx + r0 * f} ${cy}`, fill: "none", stroke: "#ccc" }));
  }
  for (const g of [0, 30, 60, 90]) {
    for (const side of [1, -1]) {
      const x = cx + side * r0 * 1.05 * Math.sin((g * Math.PI) / 180);
      const y = cy + r0 * 1.05 * Math.cos((g * Math.PI) / 180);
      svg.append(el("line", { x1: cx, y1: cy, x2: x, y2: y, stroke: "#ddd" }));
      if (side > 0 || g === 0) svg.append(el("text", { x: x + 2, y: y + 4, "font-size": 10, fill: "#555" }, `${g}°`));
    }
  }
  for (const [gamma, c, rel] of points) {
    const cosC = Math.cos((c * Math.PI) / 180);
    const sinC = Math.sin((c * Math.PI) / 180);
    const plane090 = Math.abs(cosC) >= Math.abs(sinC); // nearer the C0/180 plane
    const side = (plane090 ? cosC : sinC) >= 0 ? 1 : -1;
    const x = cx + side * r0 * rel * Math.sin((gamma * Math.PI) / 180);
    const y = cy + r0 * rel * Math.cos((gamma * Math.PI) / 180);
    svg.append(el("circle", { cx: x, cy: y, r: 1.6, fill: plane090 ? "#1557b0" : "#e65100", "fill-opacity": 0.6 }));
  }
  svg.append(el("text", { x: 4, y: size - 22, "font-size": 11, fill: "#1557b0" }, "● nearer C 0/180 (right/left)"));
  svg.append(el("text", { x: 4, y: size - 8, "font-size": 11, fill: "#e65100" }, "● nearer C 90/270"));
  svg.append(el("text", { x: size - 4, y: size - 8, "font-size": 11, fill: "#777", "text-anchor": "end" },
    `grey: extrapolated (γ > ${measuredMax.toFixed(0)}°)`));
  svg.dataset.samples = String(points.length);
  svg.dataset.measuredMaxGammaDeg = measuredMax.toFixed(2);
  return svg;
}
