// skytrace clip page: the 3D trajectory on a canvas, camera frame (x right, y down,
// z forward), drawn with "up" up. Drag to rotate, wheel to zoom, double-click to reset.
// Data comes from <script type="application/json" id="clip-data">; no library.
(function () {
  "use strict";
  var canvas = document.getElementById("trajectory");
  var source = document.getElementById("clip-data");
  if (!canvas || !source) return;
  var data = JSON.parse(source.textContent);
  var c = data.columns, k = data.intrinsics;
  function points(xs, ys, zs) {
    var out = [];
    for (var i = 0; i < xs.length; i++) {
      if (xs[i] === null || ys[i] === null || zs[i] === null) { out.push(null); continue; }
      out.push([xs[i], -ys[i], zs[i]]); // world-ish: x right, up, forward
    }
    return out;
  }
  var rawX = [], rawY = [];
  for (var i = 0; i < c.z_cue.length; i++) {
    var z = c.z_cue[i];
    rawX.push(z === null || c.u[i] === null ? null : (c.u[i] - k.cx) * z / k.fx);
    rawY.push(z === null || c.v[i] === null ? null : (c.v[i] - k.cy) * z / k.fy);
  }
  var series = [
    { name: "raw cue", colour: "#9a9a9a", pts: points(rawX, rawY, c.z_cue), dots: true },
    { name: "refined", colour: "#6fa8ff", pts: points(c.X, c.Y, c.Z), dots: false }
  ];
  if (data.truth) {
    series.unshift({ name: "truth", colour: "#f2f2f2",
      pts: points(data.truth.X, data.truth.Y, data.truth.Z), dots: false });
  }
  var refined = series[series.length - 1];
  var all = refined.pts.filter(Boolean).concat(series[series.length - 2].pts.filter(Boolean));
  all.push([0, 0, 0]);
  var centre = [0, 1, 2].map(function (j) {
    var lo = Math.min.apply(null, all.map(function (p) { return p[j]; }));
    var hi = Math.max.apply(null, all.map(function (p) { return p[j]; }));
    return (lo + hi) / 2;
  });
  var span = Math.max.apply(null, [0, 1, 2].map(function (j) {
    return Math.max.apply(null, all.map(function (p) { return Math.abs(p[j] - centre[j]); }));
  })) || 1;
  var view = { yaw: -0.6, pitch: 0.35, zoom: 1 };
  var home = { yaw: view.yaw, pitch: view.pitch, zoom: view.zoom };
  var ctx = canvas.getContext("2d");
  function project(p) {
    var x = p[0] - centre[0], y = p[1] - centre[1], z = p[2] - centre[2];
    var cy = Math.cos(view.yaw), sy = Math.sin(view.yaw);
    var x1 = cy * x + sy * z, z1 = -sy * x + cy * z;
    var cp = Math.cos(view.pitch), sp = Math.sin(view.pitch);
    var y2 = cp * y - sp * z1;
    var s = view.zoom * 0.42 * Math.min(canvas.width, canvas.height) / span;
    return [canvas.width / 2 + s * x1, canvas.height / 2 - s * y2];
  }
  function line(a, b, colour, width) {
    var p = project(a), q = project(b);
    ctx.strokeStyle = colour; ctx.lineWidth = width;
    ctx.beginPath(); ctx.moveTo(p[0], p[1]); ctx.lineTo(q[0], q[1]); ctx.stroke();
  }
  function label(p, text, colour) {
    var q = project(p);
    ctx.fillStyle = colour; ctx.font = "12px sans-serif"; ctx.fillText(text, q[0] + 4, q[1] - 4);
  }
  function draw() {
    ctx.fillStyle = "#111"; ctx.fillRect(0, 0, canvas.width, canvas.height);
    var a = span * 0.5;
    line([0, 0, 0], [a, 0, 0], "#e06666", 1); label([a, 0, 0], "x right", "#e06666");
    line([0, 0, 0], [0, a, 0], "#93c47d", 1); label([0, a, 0], "up (-y)", "#93c47d");
    line([0, 0, 0], [0, 0, a], "#6fa8dc", 1); label([0, 0, a], "z forward", "#6fa8dc");
    label([0, 0, 0], "camera", "#ffffff");
    series.forEach(function (s) {
      ctx.strokeStyle = s.colour; ctx.fillStyle = s.colour; ctx.lineWidth = 2;
      var open = false;
      ctx.beginPath();
      s.pts.forEach(function (p) {
        if (!p) { open = false; return; }
        var q = project(p);
        if (s.dots) { ctx.fillRect(q[0] - 1, q[1] - 1, 2, 2); return; }
        if (open) ctx.lineTo(q[0], q[1]); else ctx.moveTo(q[0], q[1]);
        open = true;
      });
      if (!s.dots) ctx.stroke();
    });
  }
  var drag = null;
  canvas.addEventListener("mousedown", function (e) { drag = [e.clientX, e.clientY]; });
  window.addEventListener("mouseup", function () { drag = null; });
  window.addEventListener("mousemove", function (e) {
    if (!drag) return;
    view.yaw += (e.clientX - drag[0]) * 0.01;
    view.pitch = Math.max(-1.5, Math.min(1.5, view.pitch + (e.clientY - drag[1]) * 0.01));
    drag = [e.clientX, e.clientY];
    draw();
  });
  canvas.addEventListener("wheel", function (e) {
    e.preventDefault();
    view.zoom = Math.max(0.2, Math.min(20, view.zoom * Math.exp(-e.deltaY * 0.001)));
    draw();
  }, { passive: false });
  canvas.addEventListener("dblclick", function () {
    view.yaw = home.yaw; view.pitch = home.pitch; view.zoom = home.zoom; draw();
  });
  var legend = document.getElementById("legend");
  series.forEach(function (s) {
    var item = document.createElement("span");
    var swatch = document.createElement("i");
    swatch.style.background = s.colour;
    item.appendChild(swatch);
    item.appendChild(document.createTextNode(s.name));
    legend.appendChild(item);
  });
  canvas.setAttribute("data-drawn", "1");
  draw();
})();
