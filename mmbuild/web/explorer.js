// mmbuild model explorer: the model's mean face in WebGL, one slider per leading shape and
// colour component (+-3 standard deviations), reset and random-sample buttons, orbit with the
// mouse, zoom with the wheel. No libraries, no network: the page's <script> tags hold the
// model (model.js: base64 of little-endian arrays, laid out in its header) and the shaders.
(function () {
  "use strict";

  function bytesOf(b64) {
    const s = atob(b64);
    const a = new Uint8Array(s.length);
    for (let i = 0; i < s.length; i++) a[i] = s.charCodeAt(i);
    return a.buffer;
  }

  function fail(message) {
    const el = document.getElementById("explorer-status");
    if (el) el.textContent = message;
    window.mmbuildExplorer = { ready: false, error: message };
  }

  const M = window.MMBUILD_MODEL;
  if (!M) { fail("no model data (model.js) next to the page"); return; }
  const H = M.header;
  const buf = bytesOf(M.data);
  const n3 = H.n * 3;
  const faces = new Uint32Array(buf, H.offsets.faces, H.m * 3);
  const mean = new Float32Array(buf, H.offsets.mean_shape, n3);
  const comps = new Float32Array(buf, H.offsets.shape_components, H.ks * n3);
  const cmean = H.has_color ? new Float32Array(buf, H.offsets.mean_color, n3) : null;
  const ccomps = H.has_color ? new Float32Array(buf, H.offsets.color_components, H.kc * n3) : null;
  const alpha = new Float32Array(H.ks);
  const beta = new Float32Array(H.kc);
  const pos = new Float32Array(n3), nrm = new Float32Array(n3), col = new Float32Array(n3);

  function synthesise() {
    pos.set(mean);
    for (let j = 0; j < H.ks; j++) {
      const a = alpha[j] * H.shape_std[j];
      if (a === 0) continue;
      const o = j * n3;
      for (let i = 0; i < n3; i++) pos[i] += a * comps[o + i];
    }
    if (cmean) {
      col.set(cmean);
      for (let j = 0; j < H.kc; j++) {
        const b = beta[j] * H.color_std[j];
        if (b === 0) continue;
        const o = j * n3;
        for (let i = 0; i < n3; i++) col[i] += b * ccomps[o + i];
      }
      for (let i = 0; i < n3; i++) col[i] = Math.min(1, Math.max(0, col[i]));
    } else {
      col.fill(0.75);
    }
    nrm.fill(0);
    for (let f = 0; f < H.m; f++) {
      const a = 3 * faces[3 * f], b = 3 * faces[3 * f + 1], c = 3 * faces[3 * f + 2];
      const ux = pos[b] - pos[a], uy = pos[b + 1] - pos[a + 1], uz = pos[b + 2] - pos[a + 2];
      const vx = pos[c] - pos[a], vy = pos[c + 1] - pos[a + 1], vz = pos[c + 2] - pos[a + 2];
      const nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
      for (const k of [a, b, c]) { nrm[k] += nx; nrm[k + 1] += ny; nrm[k + 2] += nz; }
    }
    for (let i = 0; i < n3; i += 3) {
      const l = Math.hypot(nrm[i], nrm[i + 1], nrm[i + 2]) || 1;
      nrm[i] /= l; nrm[i + 1] /= l; nrm[i + 2] /= l;
    }
  }

  const canvas = document.getElementById("explorer");
  const gl = canvas.getContext("webgl", { preserveDrawingBuffer: true, antialias: true });
  if (!gl) { fail("this browser has no WebGL"); return; }
  const wide = gl.getExtension("OES_element_index_uint");
  if (!wide && H.n > 65535) { fail("this browser cannot draw meshes of more than 65535 vertices"); return; }

  function shader(kind, id) {
    const s = gl.createShader(kind);
    gl.shaderSource(s, document.getElementById(id).textContent);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(id + ": " + gl.getShaderInfoLog(s));
    return s;
  }
  const prog = gl.createProgram();
  gl.attachShader(prog, shader(gl.VERTEX_SHADER, "explorer-vert"));
  gl.attachShader(prog, shader(gl.FRAGMENT_SHADER, "explorer-frag"));
  gl.linkProgram(prog);
  if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error("link: " + gl.getProgramInfoLog(prog));
  gl.useProgram(prog);

  function attribute(name) {
    const b = gl.createBuffer();
    const loc = gl.getAttribLocation(prog, name);
    gl.bindBuffer(gl.ARRAY_BUFFER, b);
    gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, 3, gl.FLOAT, false, 0, 0);
    return b;
  }
  const bPos = attribute("a_position"), bNrm = attribute("a_normal"), bCol = attribute("a_color");
  const bIdx = gl.createBuffer();
  gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, bIdx);
  gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, wide ? faces : new Uint16Array(faces), gl.STATIC_DRAW);
  const indexType = wide ? gl.UNSIGNED_INT : gl.UNSIGNED_SHORT;
  const uView = gl.getUniformLocation(prog, "u_view"), uProj = gl.getUniformLocation(prog, "u_projection");

  // orbit camera about the mean face's centre
  let cx = 0, cy = 0, cz = 0, radius = 0;
  for (let i = 0; i < n3; i += 3) { cx += mean[i]; cy += mean[i + 1]; cz += mean[i + 2]; }
  cx /= H.n; cy /= H.n; cz /= H.n;
  for (let i = 0; i < n3; i += 3) radius = Math.max(radius, Math.hypot(mean[i] - cx, mean[i + 1] - cy, mean[i + 2] - cz));
  const camera = { yaw: 0, pitch: 0, distance: 4.0 * radius };

  function view() {  // column-major: translate(0, 0, -d) * Rx(pitch) * Ry(yaw) * translate(-centre)
    const cyw = Math.cos(camera.yaw), syw = Math.sin(camera.yaw);
    const cp = Math.cos(camera.pitch), sp = Math.sin(camera.pitch);
    const r = [cyw, sp * syw, -cp * syw, 0, 0, cp, sp, 0, syw, -sp * cyw, cp * cyw, 0];
    const tx = -(r[0] * cx + r[4] * cy + r[8] * cz);
    const ty = -(r[1] * cx + r[5] * cy + r[9] * cz);
    const tz = -(r[2] * cx + r[6] * cy + r[10] * cz) - camera.distance;
    return new Float32Array([r[0], r[1], r[2], 0, r[4], r[5], r[6], 0, r[8], r[9], r[10], 0, tx, ty, tz, 1]);
  }

  function projection() {
    const f = 1 / Math.tan(0.5 * 30 * Math.PI / 180), aspect = canvas.width / canvas.height;
    const near = 0.1 * radius, far = 10 * radius + camera.distance;
    return new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) / (near - far), -1,
                             0, 0, 2 * far * near / (near - far), 0]);
  }

  function upload() {
    synthesise();
    gl.bindBuffer(gl.ARRAY_BUFFER, bPos); gl.bufferData(gl.ARRAY_BUFFER, pos, gl.DYNAMIC_DRAW);
    gl.bindBuffer(gl.ARRAY_BUFFER, bNrm); gl.bufferData(gl.ARRAY_BUFFER, nrm, gl.DYNAMIC_DRAW);
    gl.bindBuffer(gl.ARRAY_BUFFER, bCol); gl.bufferData(gl.ARRAY_BUFFER, col, gl.DYNAMIC_DRAW);
  }

  function draw() {
    gl.viewport(0, 0, canvas.width, canvas.height);
    gl.clearColor(1, 1, 1, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);
    gl.uniformMatrix4fv(uView, false, view());
    gl.uniformMatrix4fv(uProj, false, projection());
    gl.drawElements(gl.TRIANGLES, H.m * 3, indexType, 0);
  }

  // sliders, reset, random sample
  const inputs = [];
  function slider(parent, label, coefficients, j) {
    const row = document.createElement("label");
    row.className = "slider";
    const text = document.createElement("span");
    text.textContent = label;
    const input = document.createElement("input");
    Object.assign(input, { type: "range", min: -3, max: 3, step: 0.05, value: 0 });
    input.dataset.kind = coefficients === alpha ? "shape" : "color";
    input.dataset.index = j;
    input.addEventListener("input", () => { coefficients[j] = parseFloat(input.value); upload(); draw(); });
    row.append(text, input);
    parent.append(row);
    inputs.push([input, coefficients, j]);
  }
  const shapeBox = document.getElementById("shape-sliders"), colorBox = document.getElementById("color-sliders");
  for (let j = 0; j < H.ks; j++) slider(shapeBox, "shape " + (j + 1), alpha, j);
  for (let j = 0; j < H.kc; j++) slider(colorBox, "colour " + (j + 1), beta, j);

  function setAll(values) {
    for (const [input, coefficients, j] of inputs) {
      coefficients[j] = values();
      input.value = coefficients[j];
    }
    upload(); draw();
  }
  function gaussian() {  // Box-Muller, clipped to the sliders' range
    const u = 1 - Math.random(), v = Math.random();
    return Math.max(-3, Math.min(3, Math.sqrt(-2 * Math.log(u)) * Math.cos(2 * Math.PI * v)));
  }
  document.getElementById("reset").addEventListener("click", () => {
    camera.yaw = 0; camera.pitch = 0; camera.distance = 4.0 * radius; setAll(() => 0);
  });
  document.getElementById("random").addEventListener("click", () => setAll(gaussian));

  let drag = null;
  canvas.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; });
  window.addEventListener("mouseup", () => { drag = null; });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    camera.yaw += 0.01 * (e.clientX - drag[0]);
    camera.pitch = Math.max(-1.5, Math.min(1.5, camera.pitch + 0.01 * (e.clientY - drag[1])));
    drag = [e.clientX, e.clientY];
    draw();
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    camera.distance = Math.max(1.2 * radius, Math.min(10 * radius, camera.distance * Math.exp(0.001 * e.deltaY)));
    draw();
  }, { passive: false });

  upload();
  draw();
  const status = document.getElementById("explorer-status");
  if (status) status.textContent = H.n + " vertices, " + H.ks + " shape and " + H.kc + " colour components shown";
  window.mmbuildExplorer = { ready: true, draw: draw };
})();
