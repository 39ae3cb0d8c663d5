"use strict";
const $ = (id) => document.getElementById(id);
const SAMPLE = "demo/sample.jpg";
const SESSION = "demo/session.json";
let frameBitmap = null;

function headers() {
  const key = $("api-key").value.trim();
  return key ? { "Authorization": "Bearer " + key } : {};
}

async function getJson(url) {
  const r = await fetch(url, { headers: headers() });
  const body = await r.json();
  if (!r.ok) throw new Error((body.code || r.status) + ": " + (body.detail || ""));
  return body;
}

async function loadScenes() {
  $("status").textContent = "—";
  $("status").className = "";
  $("reason").textContent = "—";
  try {
    const scenes = await getJson("v1/scenes");
    const select = $("scene");
    select.textContent = "";
    for (const s of scenes) {
      const o = document.createElement("option");
      o.value = s.name;
      o.textContent = `${s.name} (${s.num_objects} objects${s.has_detector ? "" : ", no detector"})`;
      select.appendChild(o);
    }
    const demo = scenes.find((s) => s.has_detector);
    if (demo) select.value = demo.name;
  } catch (e) {
    showError(e);
    if (e.message.startsWith("unauthorized")) $("reason").textContent += " (enter the API key)";
  }
}

async function chosenImage() {
  const file = $("image").files[0];
  if (file) return file;
  const r = await fetch(SAMPLE);
  if (!r.ok) throw new Error("no bundled sample on this server: choose an image");
  return await r.blob();
}

function showError(e) {
  $("status").textContent = "error";
  $("status").className = "error";
  $("reason").textContent = e.message;
}

async function localize() {
  const button = $("go");
  button.disabled = true;
  $("status").textContent = "…";
  $("status").className = "";
  try {
    const blob = await chosenImage();
    frameBitmap = await createImageBitmap(blob);
    const camera = { width: frameBitmap.width, height: frameBitmap.height };
    for (const k of ["fx", "fy", "cx", "cy"]) camera[k] = Number($(k).value);
    const request = { scene: $("scene").value, camera, ellipse_mode: $("mode").value,
                      request_id: "demo-page" };
    const form = new FormData();
    form.append("request", JSON.stringify(request));
    form.append("image", blob, "frame");
    const r = await fetch("v1/localize", { method: "POST", body: form, headers: headers() });
    const answer = await r.json();
    if (!r.ok) throw new Error(`${answer.code}: ${answer.detail}`);
    showAnswer(answer);
    drawFrame(answer);
    drawMap(await getJson("v1/scenes/" + encodeURIComponent(answer.scene)), answer);
  } catch (e) {
    showError(e);
  } finally {
    button.disabled = false;
  }
}

// x_map of a session point: the row-major 4x4 map_from_session applied to it.
function toMap(m, p) {
  return [0, 1, 2].map((i) => m[i][0] * p[0] + m[i][1] * p[1] + m[i][2] * p[2] + m[i][3]);
}

async function alignSession() {
  const button = $("session");
  button.disabled = true;
  $("status").textContent = "…";
  $("status").className = "";
  try {
    const request = await getJson(SESSION);
    const r = await fetch("v1/localize/session", {
      method: "POST", body: JSON.stringify(request),
      headers: { ...headers(), "Content-Type": "application/json" } });
    const answer = await r.json();
    if (!r.ok) throw new Error(`${answer.code}: ${answer.detail}`);
    showAnswer(answer);
    const c = $("frame"), g = c.getContext("2d");
    g.clearRect(0, 0, c.width, c.height);
    g.fillStyle = "#333";
    g.font = "16px system-ui";
    g.fillText(`${answer.frames.length} frames of ready ellipses, no image: ` +
               answer.frames.map((f) => `${f.num_inliers} inlier(s)`).join(", "), 20, 30);
    const trail = answer.map_from_session
      ? request.frames.map((f) => toMap(answer.map_from_session.matrix, f.session_from_camera.position))
      : [];
    drawMap(await getJson("v1/scenes/" + encodeURIComponent(answer.scene)), answer, trail);
  } catch (e) {
    showError(e);
  } finally {
    button.disabled = false;
  }
}

function fmt(v, digits) { return v.map((x) => x.toFixed(digits)).join(", "); }

function showAnswer(a) {
  $("status").textContent = a.status;
  $("status").className = a.status;
  $("reason").textContent = a.failure_reason || "—";
  $("position").textContent = a.pose ? fmt(a.pose.position, 3) : "—";
  const q = a.pose && a.pose.orientation;
  $("orientation").textContent = q ? `x ${q.x.toFixed(4)} y ${q.y.toFixed(4)} z ${q.z.toFixed(4)} w ${q.w.toFixed(4)}` : "—";
  $("solver").textContent = a.quality.solver || "—";
  $("inliers").textContent = `${a.quality.num_inliers} of ${a.quality.num_detections}`;
  $("iou").textContent = a.quality.mean_iou.toFixed(3);
  $("timings").textContent = Object.entries(a.timings_ms).map(([k, v]) => `${k} ${v.toFixed(1)}`).join(", ");
}

function drawFrame(a) {
  const c = $("frame");
  c.width = frameBitmap.width;
  c.height = frameBitmap.height;
  const g = c.getContext("2d");
  g.drawImage(frameBitmap, 0, 0);
  const scale = Math.max(1, c.width / 640);
  for (const e of a.ellipses) {
    const [x1, y1, x2, y2] = e.box;
    g.strokeStyle = "rgba(255,255,255,0.45)";
    g.lineWidth = scale;
    g.setLineDash([4 * scale, 3 * scale]);
    g.strokeRect(x1, y1, x2 - x1, y2 - y1);
    g.setLineDash([]);
    const el = e.ellipse;
    g.strokeStyle = e.inlier ? "#2ecc40" : "#ff4136";
    g.lineWidth = 2 * scale;
    g.beginPath();
    g.ellipse(el.center[0], el.center[1], el.axes[0], el.axes[1], el.angle, 0, 2 * Math.PI);
    g.stroke();
    g.fillStyle = g.strokeStyle;
    g.font = `${12 * scale}px system-ui`;
    g.fillText(e.label, x1 + 2, y1 - 3);
  }
}

// Orthonormal basis (u, v) of the plane orthogonal to the map's up vector.
function groundBasis(up) {
  const n = Math.hypot(...up);
  const w = up.map((x) => x / n);
  const a = Math.abs(w[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0];
  const dot = a[0] * w[0] + a[1] * w[1] + a[2] * w[2];
  let u = a.map((x, i) => x - dot * w[i]);
  const nu = Math.hypot(...u);
  u = u.map((x) => x / nu);
  const v = [w[1] * u[2] - w[2] * u[1], w[2] * u[0] - w[0] * u[2], w[0] * u[1] - w[1] * u[0]];
  return [u, v];
}

const dot3 = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];

// The footprint of an ellipsoid along `up`: the 2x2 shape P R diag(axes²) Rᵀ Pᵀ.
function footprint(ell, u, v) {
  const cols = [0, 1, 2].map((j) => [ell.R[0][j], ell.R[1][j], ell.R[2][j]]);
  let suu = 0, suv = 0, svv = 0;
  cols.forEach((col, j) => {
    const a2 = ell.axes[j] * ell.axes[j];
    const pu = dot3(u, col), pv = dot3(v, col);
    suu += a2 * pu * pu; suv += a2 * pu * pv; svv += a2 * pv * pv;
  });
  const tr = (suu + svv) / 2, det = suu * svv - suv * suv;
  const disc = Math.sqrt(Math.max(tr * tr - det, 0));
  const l1 = tr + disc, l2 = Math.max(tr - disc, 0);
  return { center: [dot3(u, ell.center), dot3(v, ell.center)], axes: [Math.sqrt(l1), Math.sqrt(l2)],
           angle: 0.5 * Math.atan2(2 * suv, suu - svv) };
}

// The map from above, the answer's camera (and a session's earlier cameras, `trail`).
function drawMap(scene, a, trail = []) {
  const c = $("map");
  const g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  const [u, v] = groundBasis(scene.up);
  const feet = scene.objects.map((o) => ({ o, f: footprint(o.ellipsoid, u, v) }));
  const points = feet.flatMap(({ f }) => [[f.center[0] - f.axes[0], f.center[1] - f.axes[0]],
                                         [f.center[0] + f.axes[0], f.center[1] + f.axes[0]]]);
  let cam = null;
  if (a.pose) {
    const p = a.pose.position, m = a.pose.world_from_cam;
    const back = a.conventions && a.conventions.camera_axes === "opengl" ? -1 : 1;  // GL: -z
    const look = [back * m[0][2], back * m[1][2], back * m[2][2]];
    cam = { at: [dot3(u, p), dot3(v, p)], dir: [dot3(u, look), dot3(v, look)] };
    points.push(cam.at);
  }
  const earlier = trail.map((p) => [dot3(u, p), dot3(v, p)]);
  points.push(...earlier);
  const xs = points.map((p) => p[0]), ys = points.map((p) => p[1]);
  const lo = [Math.min(...xs), Math.min(...ys)], hi = [Math.max(...xs), Math.max(...ys)];
  const span = Math.max(hi[0] - lo[0], hi[1] - lo[1], 1e-6);
  const s = (c.width - 40) / span;
  const X = (p) => 20 + (p[0] - lo[0]) * s, Y = (p) => c.height - 20 - (p[1] - lo[1]) * s;
  g.font = "11px system-ui";
  for (const { o, f } of feet) {
    g.strokeStyle = "#6b7c8c";
    g.fillStyle = "rgba(107,124,140,0.15)";
    g.beginPath();
    g.ellipse(X(f.center), Y(f.center), f.axes[0] * s, Math.max(f.axes[1] * s, 0.5), -f.angle, 0, 2 * Math.PI);
    g.fill();
    g.stroke();
    g.fillStyle = "#333";
    g.fillText(scene.category_id_to_label[String(o.category_id)] || String(o.object_id),
               X(f.center) + 3, Y(f.center) - 3);
  }
  g.fillStyle = "rgba(31,111,235,0.45)";
  for (const p of earlier) {
    g.beginPath(); g.arc(X(p), Y(p), 4, 0, 2 * Math.PI); g.fill();
  }
  if (cam) {
    const n = Math.hypot(...cam.dir) || 1;
    const tip = [cam.at[0] + 0.15 * span * cam.dir[0] / n, cam.at[1] + 0.15 * span * cam.dir[1] / n];
    g.strokeStyle = g.fillStyle = "#1f6feb";
    g.lineWidth = 2;
    g.beginPath(); g.moveTo(X(cam.at), Y(cam.at)); g.lineTo(X(tip), Y(tip)); g.stroke();
    g.beginPath(); g.arc(X(cam.at), Y(cam.at), 5, 0, 2 * Math.PI); g.fill();
    g.lineWidth = 1;
  }
}

$("image").addEventListener("change", () => {
  const f = $("image").files[0];
  $("image-hint").textContent = f ? `${f.name} will be sent.` : "No file chosen: the bundled sample frame is sent.";
});
$("go").addEventListener("click", localize);
$("session").addEventListener("click", alignSession);
$("api-key").addEventListener("change", loadScenes);
loadScenes();
