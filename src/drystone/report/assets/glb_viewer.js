// drystone's offline GLB viewer: a small self-contained WebGL 1 renderer for a build report.
// MIT licence (part of drystone). No network access, no libraries.
//
// drystoneViewer(canvas, glbBase64, options) draws the triangle meshes of a binary glTF 2.0 file
// (the as-built wall written by drystone.twin.export) with flat shading, plus an optional
// translucent overlay mesh (the designed volume M_b). World frame z up, metres.
//   options.colours: {nodeName: [r, g, b]} in 0..1; options.overlay: {vertices: [[x,y,z]...],
//   faces: [[i,j,k]...]}; options.overlayColour: [r, g, b, a].
// Mouse: drag to orbit, shift-drag or right-drag to pan, wheel to zoom; double-click resets.
(function (global) {
  "use strict";

  function decodeBase64(text) {
    var binary = atob(text), bytes = new Uint8Array(binary.length);
    for (var i = 0; i < binary.length; i++) bytes[i] = binary.charCodeAt(i);
    return bytes.buffer;
  }

  function parseGlb(buffer) {
    var view = new DataView(buffer);
    if (view.getUint32(0, true) !== 0x46546c67) throw new Error("not a GLB file");
    var offset = 12, json = null, bin = null;
    while (offset < view.byteLength) {
      var length = view.getUint32(offset, true), type = view.getUint32(offset + 4, true);
      var start = offset + 8;
      if (type === 0x4e4f534a) json = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, start, length)));
      else if (type === 0x004e4942) bin = buffer.slice(start, start + length);
      offset = start + length;
    }
    return { json: json, bin: bin };
  }

  var COMPONENTS = { SCALAR: 1, VEC2: 2, VEC3: 3, VEC4: 4 };
  var TYPED = { 5120: Int8Array, 5121: Uint8Array, 5122: Int16Array, 5123: Uint16Array, 5125: Uint32Array, 5126: Float32Array };

  function readAccessor(gltf, bin, index) {
    var accessor = gltf.accessors[index], bufferView = gltf.bufferViews[accessor.bufferView];
    var Type = TYPED[accessor.componentType], size = COMPONENTS[accessor.type];
    var base = (bufferView.byteOffset || 0) + (accessor.byteOffset || 0);
    var stride = bufferView.byteStride || size * Type.BYTES_PER_ELEMENT;
    var out = new Float64Array(accessor.count * size);
    if (stride === size * Type.BYTES_PER_ELEMENT && base % Type.BYTES_PER_ELEMENT === 0) {
      var packed = new Type(bin, base, accessor.count * size);
      for (var i = 0; i < out.length; i++) out[i] = packed[i];
      return out;
    }
    var view = new DataView(bin), getter = "get" + Type.name.replace("Array", "");
    for (var k = 0; k < accessor.count; k++)
      for (var c = 0; c < size; c++)
        out[k * size + c] = view[getter](base + k * stride + c * Type.BYTES_PER_ELEMENT, true);
    return out;
  }

  // 4x4 matrices, column-major as in glTF and WebGL.
  function multiply(a, b) {
    var out = new Float64Array(16);
    for (var col = 0; col < 4; col++)
      for (var row = 0; row < 4; row++) {
        var sum = 0;
        for (var k = 0; k < 4; k++) sum += a[k * 4 + row] * b[col * 4 + k];
        out[col * 4 + row] = sum;
      }
    return out;
  }
  function identity() { var m = new Float64Array(16); m[0] = m[5] = m[10] = m[15] = 1; return m; }
  function nodeMatrix(node) {
    if (node.matrix) return Float64Array.from(node.matrix);
    var t = node.translation || [0, 0, 0], q = node.rotation || [0, 0, 0, 1], s = node.scale || [1, 1, 1];
    var x = q[0], y = q[1], z = q[2], w = q[3];
    return Float64Array.from([
      (1 - 2 * (y * y + z * z)) * s[0], 2 * (x * y + z * w) * s[0], 2 * (x * z - y * w) * s[0], 0,
      2 * (x * y - z * w) * s[1], (1 - 2 * (x * x + z * z)) * s[1], 2 * (y * z + x * w) * s[1], 0,
      2 * (x * z + y * w) * s[2], 2 * (y * z - x * w) * s[2], (1 - 2 * (x * x + y * y)) * s[2], 0,
      t[0], t[1], t[2], 1]);
  }

  // Triangles in world coordinates as flat arrays: 9 numbers per triangle.
  function collectTriangles(gltf, bin, colours, fallback) {
    var positions = [], normals = [], rgb = [];
    function visit(index, parent) {
      var node = gltf.nodes[index], world = multiply(parent, nodeMatrix(node));
      if (node.mesh !== undefined) {
        var colour = colours[node.name] || fallback;
        gltf.meshes[node.mesh].primitives.forEach(function (primitive) {
          if (primitive.mode !== undefined && primitive.mode !== 4) return;
          var p = readAccessor(gltf, bin, primitive.attributes.POSITION);
          var idx = primitive.indices !== undefined ? readAccessor(gltf, bin, primitive.indices) : null;
          var count = idx ? idx.length : p.length / 3;
          for (var i = 0; i < count; i += 3) appendTriangle(positions, normals, rgb, p, idx, i, world, colour);
        });
      }
      (node.children || []).forEach(function (child) { visit(child, world); });
    }
    var scene = gltf.scenes[gltf.scene || 0];
    scene.nodes.forEach(function (index) { visit(index, identity()); });
    return { positions: positions, normals: normals, colours: rgb };
  }

  function appendTriangle(positions, normals, rgb, p, idx, i, m, colour) {
    var corners = [];
    for (var c = 0; c < 3; c++) {
      var v = idx ? idx[i + c] : i + c, x = p[3 * v], y = p[3 * v + 1], z = p[3 * v + 2];
      corners.push([m[0] * x + m[4] * y + m[8] * z + m[12], m[1] * x + m[5] * y + m[9] * z + m[13],
                    m[2] * x + m[6] * y + m[10] * z + m[14]]);
    }
    var a = corners[0], b = corners[1], d = corners[2];
    var u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]], w = [d[0] - a[0], d[1] - a[1], d[2] - a[2]];
    var n = [u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0]];
    var len = Math.hypot(n[0], n[1], n[2]) || 1;
    for (var k = 0; k < 3; k++) {
      positions.push(corners[k][0], corners[k][1], corners[k][2]);
      normals.push(n[0] / len, n[1] / len, n[2] / len);
      rgb.push(colour[0], colour[1], colour[2]);
    }
  }

  var VERTEX = "attribute vec3 position; attribute vec3 normal; attribute vec3 colour;" +
    "uniform mat4 viewProjection; uniform mat4 view; varying vec3 vNormal; varying vec3 vColour;" +
    "void main() { gl_Position = viewProjection * vec4(position, 1.0);" +
    " vNormal = (view * vec4(normal, 0.0)).xyz; vColour = colour; }";
  var FRAGMENT = "precision mediump float; varying vec3 vNormal; varying vec3 vColour; uniform float alpha;" +
    "void main() { float light = 0.35 + 0.65 * abs(normalize(vNormal).z);" +
    " gl_FragColor = vec4(vColour * light, alpha); }";

  function program(gl) {
    function shader(type, source) {
      var s = gl.createShader(type);
      gl.shaderSource(s, source); gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
      return s;
    }
    var p = gl.createProgram();
    gl.attachShader(p, shader(gl.VERTEX_SHADER, VERTEX));
    gl.attachShader(p, shader(gl.FRAGMENT_SHADER, FRAGMENT));
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
    return p;
  }

  function upload(gl, triangles) {
    function buffer(values) {
      var b = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, b);
      gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(values), gl.STATIC_DRAW);
      return b;
    }
    return { position: buffer(triangles.positions), normal: buffer(triangles.normals),
             colour: buffer(triangles.colours), count: triangles.positions.length / 3 };
  }

  function perspective(fovy, aspect, near, far) {
    var f = 1 / Math.tan(fovy / 2), m = new Float64Array(16);
    m[0] = f / aspect; m[5] = f; m[10] = (far + near) / (near - far); m[11] = -1; m[14] = 2 * far * near / (near - far);
    return m;
  }
  function lookAt(eye, target, up) {
    var z = normalise([eye[0] - target[0], eye[1] - target[1], eye[2] - target[2]]);
    var x = normalise(cross(up, z)), y = cross(z, x), m = identity();
    m[0] = x[0]; m[4] = x[1]; m[8] = x[2]; m[1] = y[0]; m[5] = y[1]; m[9] = y[2];
    m[2] = z[0]; m[6] = z[1]; m[10] = z[2];
    m[12] = -dot(x, eye); m[13] = -dot(y, eye); m[14] = -dot(z, eye);
    return m;
  }
  function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
  function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
  function normalise(a) { var l = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0] / l, a[1] / l, a[2] / l]; }

  function bounds(values) {
    var low = [Infinity, Infinity, Infinity], high = [-Infinity, -Infinity, -Infinity];
    for (var i = 0; i < values.length; i += 3)
      for (var k = 0; k < 3; k++) { low[k] = Math.min(low[k], values[i + k]); high[k] = Math.max(high[k], values[i + k]); }
    return { low: low, high: high };
  }

  function drystoneViewer(canvas, glbBase64, options) {
    options = options || {};
    var gl = canvas.getContext("webgl", { antialias: true });
    if (!gl) { canvas.insertAdjacentText("afterend", "WebGL is not available in this browser."); return; }
    var glb = parseGlb(decodeBase64(glbBase64));
    var solids = upload(gl, collectTriangles(glb.json, glb.bin, options.colours || {}, [0.65, 0.65, 0.62]));
    var overlayTriangles = null, overlay = null;
    if (options.overlay) {
      var flat = [], faces = [];
      options.overlay.vertices.forEach(function (v) { flat.push(v[0], v[1], v[2]); });
      options.overlay.faces.forEach(function (f) { faces.push(f[0], f[1], f[2]); });
      overlayTriangles = { positions: [], normals: [], colours: [] };
      var colour = options.overlayColour || [0.9, 0.75, 0.35, 0.22];
      for (var i = 0; i < faces.length; i += 3)
        appendTriangle(overlayTriangles.positions, overlayTriangles.normals, overlayTriangles.colours, flat, faces, i, identity(), colour);
      overlay = upload(gl, overlayTriangles);
      overlay.alpha = colour[3];
    }
    var box = bounds(overlayTriangles ? overlayTriangles.positions : collectTriangles(glb.json, glb.bin, {}, [0, 0, 0]).positions);
    var centre = [0, 1, 2].map(function (k) { return 0.5 * (box.low[k] + box.high[k]); });
    var radius = 0.5 * Math.hypot(box.high[0] - box.low[0], box.high[1] - box.low[1], box.high[2] - box.low[2]) || 1;
    var home = { azimuth: -Math.PI / 2.5, elevation: 0.35, distance: 1.9 * radius, target: centre.slice() };
    var camera = JSON.parse(JSON.stringify(home));
    var shaders = program(gl);
    var loc = { position: gl.getAttribLocation(shaders, "position"), normal: gl.getAttribLocation(shaders, "normal"),
                colour: gl.getAttribLocation(shaders, "colour"), viewProjection: gl.getUniformLocation(shaders, "viewProjection"),
                view: gl.getUniformLocation(shaders, "view"), alpha: gl.getUniformLocation(shaders, "alpha") };

    function bind(mesh) {
      [["position", mesh.position], ["normal", mesh.normal], ["colour", mesh.colour]].forEach(function (pair) {
        gl.bindBuffer(gl.ARRAY_BUFFER, pair[1]);
        gl.enableVertexAttribArray(loc[pair[0]]);
        gl.vertexAttribPointer(loc[pair[0]], 3, gl.FLOAT, false, 0, 0);
      });
    }

    function draw() {
      var width = canvas.clientWidth, height = canvas.clientHeight;
      if (canvas.width !== width || canvas.height !== height) { canvas.width = width; canvas.height = height; }
      gl.viewport(0, 0, canvas.width, canvas.height);
      gl.clearColor(0.97, 0.97, 0.96, 1); gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      var ce = Math.cos(camera.elevation), t = camera.target;
      var eye = [t[0] + camera.distance * ce * Math.cos(camera.azimuth), t[1] + camera.distance * ce * Math.sin(camera.azimuth),
                 t[2] + camera.distance * Math.sin(camera.elevation)];
      var view = lookAt(eye, t, [0, 0, 1]);
      var projection = perspective(0.8, canvas.width / Math.max(canvas.height, 1), radius * 0.01, radius * 20);
      gl.useProgram(shaders);
      gl.uniformMatrix4fv(loc.viewProjection, false, new Float32Array(multiply(projection, view)));
      gl.uniformMatrix4fv(loc.view, false, new Float32Array(view));
      gl.enable(gl.DEPTH_TEST); gl.disable(gl.BLEND); gl.depthMask(true);
      gl.uniform1f(loc.alpha, 1.0); bind(solids); gl.drawArrays(gl.TRIANGLES, 0, solids.count);
      if (overlay && options.showOverlay !== false) {
        gl.enable(gl.BLEND); gl.blendFunc(gl.SRC_ALPHA, gl.ONE_MINUS_SRC_ALPHA); gl.depthMask(false);
        gl.uniform1f(loc.alpha, overlay.alpha); bind(overlay); gl.drawArrays(gl.TRIANGLES, 0, overlay.count);
        gl.depthMask(true);
      }
    }

    var dragging = null;
    canvas.addEventListener("contextmenu", function (e) { e.preventDefault(); });
    canvas.addEventListener("mousedown", function (e) { dragging = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2 }; });
    global.addEventListener("mouseup", function () { dragging = null; });
    global.addEventListener("mousemove", function (e) {
      if (!dragging) return;
      var dx = e.clientX - dragging.x, dy = e.clientY - dragging.y;
      dragging.x = e.clientX; dragging.y = e.clientY;
      if (dragging.pan) {
        var scale = camera.distance / canvas.clientHeight, a = camera.azimuth;
        var right = [-Math.sin(a), Math.cos(a), 0];
        camera.target[0] -= scale * dx * right[0]; camera.target[1] -= scale * dx * right[1];
        camera.target[2] += scale * dy;
      } else {
        camera.azimuth -= dx * 0.008;
        camera.elevation = Math.max(-1.5, Math.min(1.5, camera.elevation + dy * 0.008));
      }
      draw();
    });
    canvas.addEventListener("wheel", function (e) {
      e.preventDefault();
      camera.distance *= Math.exp(0.001 * e.deltaY);
      draw();
    }, { passive: false });
    canvas.addEventListener("dblclick", function () { camera = JSON.parse(JSON.stringify(home)); draw(); });
    global.addEventListener("resize", draw);
    draw();
    return { draw: draw, setOverlay: function (visible) { options.showOverlay = visible; draw(); } };
  }

  drystoneViewer.parseGlb = parseGlb;  // exposed for tests
  drystoneViewer.collectTriangles = collectTriangles;
  drystoneViewer.decodeBase64 = decodeBase64;
  global.drystoneViewer = drystoneViewer;
})(typeof window !== "undefined" ? window : globalThis);
