// Built-in object meshes as OBJ text, their origin at the bottom centre (so an object placed
// on a surface point with offset 0 stands on it), +z up, sizes in metres.

function obj(vertices, faces) {
  const v = vertices.map((p) => `v ${p.map((x) => x.toFixed(6)).join(" ")}`);
  const f = faces.map((t) => `f ${t.map((i) => i + 1).join(" ")}`);
  return [...v, ...f, ""].join("\n");
}

/** A UV sphere of radius `r` resting on z = 0. */
export function sphere(r, segments = 24, rings = 16) {
  const vertices = [];
  const faces = [];
  for (let i = 0; i <= rings; i++) {
    const theta = (Math.PI * i) / rings;
    for (let j = 0; j < segments; j++) {
      const phi = (2 * Math.PI * j) / segments;
      vertices.push([r * Math.sin(theta) * Math.cos(phi), r * Math.sin(theta) * Math.sin(phi), r + r * Math.cos(theta)]);
    }
  }
  for (let i = 0; i < rings; i++) {
    for (let j = 0; j < segments; j++) {
      const a = i * segments + j;
      const b = i * segments + ((j + 1) % segments);
      const c = a + segments;
      const d = b + segments;
      if (i > 0) faces.push([a, c, b]);
      if (i < rings - 1) faces.push([b, c, d]);
    }
  }
  return obj(vertices, faces);
}

/** A cube of edge `s` standing on z = 0. */
export function cube(s) {
  const h = s / 2;
  const vertices = [];
  for (const z of [0, s]) for (const y of [-h, h]) for (const x of [-h, h]) vertices.push([x, y, z]);
  const quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
  return obj(vertices, quads.flatMap(([a, b, c, d]) => [[a, b, c], [a, c, d]]));
}

/** A closed cylinder of radius `r` and height 2r standing on z = 0. */
export function cylinder(r, segments = 32) {
  const vertices = [[0, 0, 0], [0, 0, 2 * r]];
  const faces = [];
  for (let j = 0; j < segments; j++) {
    const phi = (2 * Math.PI * j) / segments;
    vertices.push([r * Math.cos(phi), r * Math.sin(phi), 0], [r * Math.cos(phi), r * Math.sin(phi), 2 * r]);
  }
  for (let j = 0; j < segments; j++) {
    const a = 2 + 2 * j;
    const b = 2 + 2 * ((j + 1) % segments);
    faces.push([0, b, a], [1, a + 1, b + 1], [a, b, b + 1], [a, b + 1, a + 1]);
  }
  return obj(vertices, faces);
}

/** An uploaded OBJ scaled by `factor`, without material references (the API refuses them). */
export function scaledObj(text, factor) {
  return text.split(/\r?\n/).filter((line) => !/^\s*(mtllib|usemtl)\b/.test(line)).map((line) => {
    const m = /^v\s+(\S+)\s+(\S+)\s+(\S+)(.*)$/.exec(line);
    if (!m) return line;
    return `v ${[m[1], m[2], m[3]].map((x) => (Number(x) * factor).toFixed(6)).join(" ")}${m[4]}`;
  }).join("\n");
}
