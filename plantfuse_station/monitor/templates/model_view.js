// The capture page's 3-D view of the plant model: raw WebGL 1, no library.
// Reads the station's plant_model.glb (glTF 2.0 binary: POSITION, NORMAL, COLOR_0,
// _SOURCE_VERTEX, indices) and, for NDVI or a band, the model's per-vertex values from
// /api/captures/<id>/model/values (float32, one per model vertex; _SOURCE_VERTEX says which
// model vertex each drawn vertex shows). Drag: rotate; wheel: zoom; double-click: reset.
(function () {
  "use strict";
  var root = document.getElementById("model");
  if (!root) return;
  var canvas = document.getElementById("model-view");
  var select = document.getElementById("model-colour");
  var note = document.getElementById("model-note");
  var state = { ready: false, colouring: "", draws: 0, error: "" };
  window.plantModelView = state;

  function fail(msg) {
    state.error = msg;
    note.textContent = "3-D view unavailable: " + msg;
  }

  var gl = canvas.getContext("webgl", { preserveDrawingBuffer: true, antialias: true });
  if (!gl) { fail("this browser has no WebGL"); return; }

  // ---------------------------------------------------------------- GLB (glTF 2.0 section 4.4)
  function parseGlb(buf) {
    var dv = new DataView(buf);
    if (buf.byteLength < 20 || dv.getUint32(0, true) !== 0x46546C67) throw new Error("not a GLB file");
    if (dv.getUint32(4, true) !== 2) throw new Error("GLB version " + dv.getUint32(4, true) + ", not 2");
    if (dv.getUint32(8, true) !== buf.byteLength) throw new Error("GLB length field does not match the file");
    var jsonLen = dv.getUint32(12, true);
    if (dv.getUint32(16, true) !== 0x4E4F534A) throw new Error("GLB first chunk is not JSON");
    var doc = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 20, jsonLen)));
    var binStart = 20 + jsonLen;
    var binLen = dv.getUint32(binStart, true);
    if (dv.getUint32(binStart + 4, true) !== 0x004E4942) throw new Error("GLB second chunk is not BIN");
    return { doc: doc, bin: buf.slice(binStart + 8, binStart + 8 + binLen) };
  }

  var TYPES = { 5126: Float32Array, 5121: Uint8Array, 5123: Uint16Array, 5125: Uint32Array };
  var SIZES = { SCALAR: 1, VEC3: 3, VEC4: 4 };
  function accessor(glb, index) {
    var a = glb.doc.accessors[index];
    var v = glb.doc.bufferViews[a.bufferView];
    var T = TYPES[a.componentType];
    if (!T) throw new Error("accessor " + index + ": component type " + a.componentType);
    var n = a.count * SIZES[a.type];
    var off = (v.byteOffset || 0) + (a.byteOffset || 0);
    if (off + n * T.BYTES_PER_ELEMENT > glb.bin.byteLength) throw new Error("accessor " + index + " runs past the buffer");
    return { array: new T(glb.bin, off, n), type: a.componentType, meta: a };
  }

  // ---------------------------------------------------------------- colour maps
  // viridis and RdYlGn, 5 stops each (matplotlib's), linearly interpolated
  var MAPS = {
    viridis: [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]],
    rdylgn: [[165, 0, 38], [249, 142, 82], [255, 255, 191], [134, 203, 102], [0, 104, 55]]
  };
  function cmap(name, t) {
    var s = MAPS[name], x = Math.min(Math.max(t, 0), 1) * (s.length - 1);
    var i = Math.min(Math.floor(x), s.length - 2), f = x - i;
    return [0, 1, 2].map(function (c) { return Math.round(s[i][c] + f * (s[i + 1][c] - s[i][c])); });
  }
  function percentile(sorted, q) {
    if (!sorted.length) return NaN;
    var x = q * (sorted.length - 1), i = Math.floor(x), f = x - i;
    return i + 1 < sorted.length ? sorted[i] + f * (sorted[i + 1] - sorted[i]) : sorted[i];
  }

  // ---------------------------------------------------------------- GL
  function shader(type, src) {
    var s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
    return s;
  }
  var prog = gl.createProgram();
  gl.attachShader(prog, shader(gl.VERTEX_SHADER,
    "attribute vec3 pos; attribute vec3 nrm; attribute vec3 col;" +
    "uniform mat4 mvp; uniform mat4 model; varying vec3 vcol; varying vec3 vn;" +
    "void main() { gl_Position = mvp * vec4(pos, 1.0); vn = mat3(model) * nrm; vcol = col; }"));
  gl.attachShader(prog, shader(gl.FRAGMENT_SHADER,
    "precision mediump float; varying vec3 vcol; varying vec3 vn;" +
    "void main() { vec3 n = normalize(vn); float l = 0.4 + 0.6 * abs(dot(n, normalize(vec3(0.3, 0.5, 1.0))));" +
    " gl_FragColor = vec4(vcol * l, 1.0); }"));
  gl.linkProgram(prog);
  if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) { fail(gl.getProgramInfoLog(prog)); return; }

  function mul(a, b) { // 4x4, column-major
    var o = new Float32Array(16);
    for (var c = 0; c < 4; c++) for (var r = 0; r < 4; r++) {
      var s = 0;
      for (var k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
      o[c * 4 + r] = s;
    }
    return o;
  }
  function perspective(fovy, aspect, near, far) {
    var f = 1 / Math.tan(fovy / 2), o = new Float32Array(16);
    o[0] = f / aspect; o[5] = f; o[10] = (far + near) / (near - far); o[11] = -1;
    o[14] = 2 * far * near / (near - far);
    return o;
  }
  function rotX(a) { var c = Math.cos(a), s = Math.sin(a); return new Float32Array([1, 0, 0, 0, 0, c, s, 0, 0, -s, c, 0, 0, 0, 0, 1]); }
  function rotZ(a) { var c = Math.cos(a), s = Math.sin(a); return new Float32Array([c, s, 0, 0, -s, c, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]); }
  function translate(x, y, z) { var o = new Float32Array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, x, y, z, 1]); return o; }

  var view = { yaw: 0.6, pitch: -1.0, dist: 2.6 };
  var mesh = null;

  function draw() {
    if (!mesh) return;
    var w = canvas.clientWidth || canvas.width, h = canvas.clientHeight || canvas.height;
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    gl.viewport(0, 0, canvas.width, canvas.height);
    gl.clearColor(0.96, 0.96, 0.96, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);
    // station frame (+Z up) centred on the model, scaled to unit radius
    var model = mul(rotX(view.pitch), mul(rotZ(view.yaw), mul(
      new Float32Array([mesh.scale, 0, 0, 0, 0, mesh.scale, 0, 0, 0, 0, mesh.scale, 0, 0, 0, 0, 1]),
      translate(-mesh.centre[0], -mesh.centre[1], -mesh.centre[2]))));
    var mvp = mul(perspective(0.7, canvas.width / canvas.height, 0.05, 50), mul(translate(0, 0, -view.dist), model));
    gl.useProgram(prog);
    gl.uniformMatrix4fv(gl.getUniformLocation(prog, "mvp"), false, mvp);
    gl.uniformMatrix4fv(gl.getUniformLocation(prog, "model"), false, model);
    [["pos", mesh.pos, 3, gl.FLOAT, false], ["nrm", mesh.nrm, 3, gl.FLOAT, false],
     ["col", mesh.col, 3, gl.UNSIGNED_BYTE, true]].forEach(function (a) {
      var loc = gl.getAttribLocation(prog, a[0]);
      gl.bindBuffer(gl.ARRAY_BUFFER, a[1]);
      gl.enableVertexAttribArray(loc);
      gl.vertexAttribPointer(loc, a[2], a[3], a[4], 0, 0);
    });
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, mesh.idx);
    gl.drawElements(gl.TRIANGLES, mesh.count, mesh.idxType, 0);
    state.draws += 1;
  }
  var pending = false;
  function redraw() {
    if (pending) return;
    pending = true;
    requestAnimationFrame(function () { pending = false; draw(); });
  }

  function upload(target, data) {
    var b = gl.createBuffer();
    gl.bindBuffer(target, b);
    gl.bufferData(target, data, gl.STATIC_DRAW);
    return b;
  }

  function setColours(rgb, label) {
    gl.bindBuffer(gl.ARRAY_BUFFER, mesh.col);
    gl.bufferData(gl.ARRAY_BUFFER, rgb, gl.STATIC_DRAW);
    state.colouring = select.value;
    note.textContent = label;
    draw();
  }

  function colourBy(value) {
    if (value === "rgb") {
      setColours(mesh.rgb, "true colour from the spectra; drag to rotate, wheel to zoom, double-click to reset");
      return Promise.resolve();
    }
    var url = api + "/values?" + (value === "ndvi" ? "field=ndvi" : "band=" + value.split(":")[1]);
    return fetch(url).then(function (r) {
      if (!r.ok) return r.text().then(function (t) { throw new Error(url + ": " + r.status + " " + t); });
      return r.arrayBuffer();
    }).then(function (buf) {
      var vals = new Float32Array(buf), n = mesh.source.length, out = new Uint8Array(n * 3);
      var shown = new Float32Array(n), finite = [];
      for (var i = 0; i < n; i++) {
        var v = vals[mesh.source[i]];
        shown[i] = v;
        if (isFinite(v)) finite.push(v);
      }
      finite.sort(function (a, b) { return a - b; });
      var ndvi = value === "ndvi";
      var lo = ndvi ? -0.2 : percentile(finite, 0.01), hi = ndvi ? 0.9 : percentile(finite, 0.99);
      if (!(hi > lo)) hi = lo + 1;
      for (var j = 0; j < n; j++) {
        var c = isFinite(shown[j]) ? cmap(ndvi ? "rdylgn" : "viridis", (shown[j] - lo) / (hi - lo)) : [128, 128, 128];
        out[j * 3] = c[0]; out[j * 3 + 1] = c[1]; out[j * 3 + 2] = c[2];
      }
      var name = select.options[select.selectedIndex].text;
      setColours(out, name + ": " + lo.toPrecision(3) + " (dark) to " + hi.toPrecision(3) + " (bright)" +
        (ndvi ? "" : ", 1st-99th percentile of the model's vertices") + "; grey: no value");
    });
  }

  var api = root.getAttribute("data-api");
  fetch(api).then(function (r) {
    if (!r.ok) throw new Error(api + ": " + r.status);
    return r.json();
  }).then(function (meta) {
    return fetch(meta.glb).then(function (r) {
      if (!r.ok) throw new Error(meta.glb + ": " + r.status);
      return r.arrayBuffer();
    });
  }).then(function (buf) {
    var glb = parseGlb(buf);
    var prim = glb.doc.meshes[0].primitives[0];
    var pos = accessor(glb, prim.attributes.POSITION), nrm = accessor(glb, prim.attributes.NORMAL);
    var col = accessor(glb, prim.attributes.COLOR_0), src = accessor(glb, prim.attributes._SOURCE_VERTEX);
    var idx = accessor(glb, prim.indices);
    if (idx.type === 5125 && !gl.getExtension("OES_element_index_uint")) throw new Error("no 32-bit indices");
    var n = pos.meta.count;
    var rgb = new Uint8Array(n * 3);
    for (var i = 0; i < n; i++) for (var c = 0; c < 3; c++) rgb[i * 3 + c] = col.array[i * 4 + c];
    // framed on the bulk of the plant: the median vertex, and the 98th percentile of the
    // distances from it (a stray fragment far off does not shrink the plant to a dot)
    var centre = [0, 1, 2].map(function (k) {
      var a = [];
      for (var i = 0; i < n; i++) a.push(pos.array[i * 3 + k]);
      a.sort(function (x, y) { return x - y; });
      return percentile(a, 0.5);
    });
    var dist = [];
    for (var j = 0; j < n; j++) {
      dist.push(Math.hypot(pos.array[j * 3] - centre[0], pos.array[j * 3 + 1] - centre[1], pos.array[j * 3 + 2] - centre[2]));
    }
    dist.sort(function (x, y) { return x - y; });
    var radius = percentile(dist, 0.98);
    mesh = {
      pos: upload(gl.ARRAY_BUFFER, new Float32Array(pos.array)),
      nrm: upload(gl.ARRAY_BUFFER, new Float32Array(nrm.array)),
      col: upload(gl.ARRAY_BUFFER, rgb),
      idx: upload(gl.ELEMENT_ARRAY_BUFFER, idx.type === 5125 ? new Uint32Array(idx.array) : new Uint16Array(idx.array)),
      idxType: idx.type === 5125 ? gl.UNSIGNED_INT : gl.UNSIGNED_SHORT,
      count: idx.meta.count,
      rgb: rgb,
      source: Uint32Array.from(src.array),
      centre: centre,
      scale: 1 / Math.max(radius, 1e-6)
    };
    return colourBy(select.value);
  }).then(function () {
    state.ready = true;
  }).catch(function (e) { fail(e.message); });

  select.addEventListener("change", function () {
    state.ready = false;
    colourBy(select.value).then(function () { state.ready = true; }).catch(function (e) { fail(e.message); });
  });
  var drag = null;
  canvas.addEventListener("mousedown", function (e) { drag = [e.clientX, e.clientY]; e.preventDefault(); });
  window.addEventListener("mouseup", function () { drag = null; });
  window.addEventListener("mousemove", function (e) {
    if (!drag) return;
    view.yaw += (e.clientX - drag[0]) * 0.01;
    view.pitch = Math.min(0, Math.max(-Math.PI, view.pitch + (e.clientY - drag[1]) * 0.01));
    drag = [e.clientX, e.clientY];
    redraw();
  });
  canvas.addEventListener("wheel", function (e) {
    view.dist = Math.min(10, Math.max(0.8, view.dist * Math.exp(e.deltaY * 0.001)));
    e.preventDefault();
    redraw();
  }, { passive: false });
  canvas.addEventListener("dblclick", function () { view = { yaw: 0.6, pitch: -1.0, dist: 2.6 }; redraw(); });
  window.addEventListener("resize", redraw);
})();
