// The COLMAP text model of a view (cameras.txt, images.txt) and the projection of a world
// point to its pixel, in the bundle's convention (upper-left pixel centre at (0.5, 0.5)).
// Lens distortion is ignored: this only marks the light on the photo.

function rows(text) {
  return text.split(/\r?\n/).map((l) => l.trim()).filter((l) => l && !l.startsWith("#"));
}

/** {view: {fx, fy, cx, cy, R, t}} from the two files' texts. */
export function parseColmap(camerasTxt, imagesTxt) {
  const intrinsics = {};
  for (const line of rows(camerasTxt)) {
    const [id, model, , , ...p] = line.split(/\s+/);
    const v = p.map(Number);
    const single = model.startsWith("SIMPLE") || model === "RADIAL";
    intrinsics[id] = single ? { fx: v[0], fy: v[0], cx: v[1], cy: v[2] } : { fx: v[0], fy: v[1], cx: v[2], cy: v[3] };
  }
  const views = {};
  // keep empty lines here: each image's line is followed by its 2D points' line, maybe empty
  const images = imagesTxt.split(/\r?\n/).filter((l) => !l.trim().startsWith("#"));
  for (let i = 0; i < images.length; i++) {
    const f = images[i].trim().split(/\s+/);
    if (f.length < 10 || !intrinsics[f[8]]) continue;
    const [w, x, y, z, tx, ty, tz] = f.slice(1, 8).map(Number);
    const R = [
      [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ];
    views[f.slice(9).join(" ")] = { ...intrinsics[f[8]], R, t: [tx, ty, tz] };
    i++; // the next line holds the image's 2D points
  }
  return views;
}

/** The pixel [u, v] of world point `p`, and whether it is in front of the camera. */
export function project(cam, p) {
  const c = cam.R.map((row, k) => row[0] * p[0] + row[1] * p[1] + row[2] * p[2] + cam.t[k]);
  return { pixel: [cam.fx * (c[0] / c[2]) + cam.cx, cam.fy * (c[1] / c[2]) + cam.cy], inFront: c[2] > 0 };
}
