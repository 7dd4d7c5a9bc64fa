/* The project's map pages: every map's data is a JSON block in the page (see catalog/webmap.py);
   this draws it with Leaflet, which the page also carries. No request leaves the page unless a
   tile layer was asked for. */
(function () {
  "use strict";
  var maps = [];
  window.dusMaps = maps;

  function esc(s) {
    return String(s).replace(/[&<>"']/g, function (c) {
      return {"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c];
    });
  }

  function popupHtml(rows, title) {
    var h = title ? "<b>" + esc(title) + "</b>" : "";
    h += "<table class='dus-popup'>";
    rows.forEach(function (r) { h += "<tr><th>" + esc(r[0]) + "</th><td>" + esc(r[1]) + "</td></tr>"; });
    return h + "</table>";
  }

  function vectorLayer(spec) {
    return L.geoJSON(spec.features, {
      style: function (f) { return (f.properties && f.properties._style) || {}; },
      pointToLayer: function (f, latlng) {
        var st = (f.properties && f.properties._style) || {};
        if (f.properties && f.properties._radius_m) {
          return L.circle(latlng, Object.assign({}, st, {radius: f.properties._radius_m}));
        }
        return L.circleMarker(latlng, st);
      },
      onEachFeature: function (f, layer) {
        var p = f.properties || {};
        if (p._popup) { layer.bindPopup(popupHtml(p._popup, p._title)); }
      }
    });
  }

  function imageLayer(spec) {
    return L.layerGroup(spec.images.map(function (im) {
      return L.imageOverlay(im.url, im.bounds, {opacity: im.opacity == null ? 1 : im.opacity,
                                                className: "dus-overlay", alt: im.name || ""});
    }));
  }

  function legendControl(entries) {
    var c = L.control({position: "bottomright"});
    c.onAdd = function () {
      var div = L.DomUtil.create("div", "dus-legend leaflet-bar");
      var h = "";
      entries.forEach(function (e) {
        h += "<div class='dus-legend-row'><span class='dus-swatch dus-swatch-" + esc(e.shape || "point") +
             "' style='--c:" + esc(e.colour) + "'></span>" + esc(e.label) + "</div>";
      });
      div.innerHTML = h;
      return div;
    };
    return c;
  }

  // "Zoom to" links, one per feature of a layer (the districts), for results spread over a city
  function zoomControl(layer) {
    var c = L.control({position: "bottomleft"});
    c.onAdd = function (map) {
      var div = L.DomUtil.create("div", "dus-zoomto leaflet-bar");
      div.appendChild(document.createTextNode("zoom to: "));
      layer.eachLayer(function (f) {
        var a = L.DomUtil.create("a", "", div);
        a.href = "#";
        a.textContent = (f.feature.properties && f.feature.properties._title) || "?";
        L.DomEvent.on(a, "click", function (ev) { L.DomEvent.preventDefault(ev); map.fitBounds(f.getBounds()); });
        div.appendChild(document.createTextNode(" "));
      });
      L.DomEvent.disableClickPropagation(div);
      return div;
    };
    return c;
  }

  function statusControl() {
    var c = L.control({position: "topleft"});
    c.onAdd = function () {
      var div = L.DomUtil.create("div", "dus-status leaflet-bar");
      div.setAttribute("data-state", "waiting");
      div.innerHTML = "<div class='dus-state'>waiting for the track</div><table></table>";
      return div;
    };
    return c;
  }

  function live(map, spec, el) {
    var st = statusControl().addTo(map);
    var box = st.getContainer();
    var state = {marker: null, circle: null, trail: L.polyline([], {color: "#2166ac", weight: 3,
                 className: "dus-live-trail"}).addTo(map), fixes: [], frames: 0, messages: 0,
                 last: {}, source: null};
    var keep = spec.trail || 50;

    function show() {
      var f = state.last;
      var rate = null;
      if (state.fixes.length > 1) {
        var span = state.fixes[state.fixes.length - 1] - state.fixes[0];
        if (span > 0) { rate = (state.fixes.length - 1) / span; }
      }
      var rows = [["frame", f.frame == null ? "" : f.frame], ["district", f.district || ""],
                  ["confidence", f.confidence == null ? "" : f.confidence.toFixed(2)],
                  ["accuracy", f.accuracy_m == null ? "" : f.accuracy_m.toFixed(1) + " m"],
                  ["latency", f.latency_s == null ? "" : f.latency_s.toFixed(2) + " s"],
                  ["messages", state.messages + (rate == null ? "" : " (" + rate.toFixed(1) + " Hz)")]];
      box.setAttribute("data-state", f.state || "waiting");
      box.querySelector(".dus-state").textContent = f.state || "waiting for the track";
      var t = "";
      rows.forEach(function (r) { t += "<tr><th>" + esc(r[0]) + "</th><td>" + esc(r[1]) + "</td></tr>"; });
      box.querySelector("table").innerHTML = t;
    }

    function move(lat, lon, radius, fix) {
      var ll = L.latLng(lat, lon);
      if (!state.marker) {
        state.circle = L.circle(ll, {radius: radius || 1, color: "#2166ac", weight: 1, fillOpacity: 0.15,
                                     className: "dus-live-accuracy"}).addTo(map);
        state.marker = L.circleMarker(ll, {radius: 7, color: "#fff", weight: 2, fillColor: "#2166ac",
                                           fillOpacity: 1, className: "dus-live-position"}).addTo(map);
      }
      state.marker.setLatLng(ll);
      state.circle.setLatLng(ll);
      if (radius) { state.circle.setRadius(radius); }
      var pts = state.trail.getLatLngs();
      pts.push(ll);
      while (pts.length > keep) { pts.shift(); }
      state.trail.setLatLngs(pts);
      if (spec.follow !== false && !map.getBounds().pad(-0.2).contains(ll)) { map.panTo(ll); }
    }

    function stale(yes) {
      if (state.marker) {
        state.marker.setStyle({fillColor: yes ? "#999" : "#2166ac"});
      }
    }

    var src = new EventSource(spec.events);
    state.source = src;
    src.addEventListener("frame", function (ev) {
      var f = JSON.parse(ev.data);
      state.frames += 1;
      Object.assign(state.last, {frame: f.frame, state: f.state, district: f.district,
                                 confidence: f.confidence});
      if (f.state !== "tracking") { stale(true); }
      show();
    });
    src.addEventListener("fix", function (ev) {
      var m = JSON.parse(ev.data);
      state.messages += 1;
      state.fixes.push(m.unix_s);
      while (state.fixes.length > 20) { state.fixes.shift(); }
      if (m.latency_s != null) { state.last.latency_s = m.latency_s; }
      if (m.fix_type >= 2 && m.lat != null) {
        state.last.accuracy_m = m.horiz_accuracy_m;
        move(m.lat, m.lon, m.horiz_accuracy_m, true);
        stale(false);
      } else {
        state.last.accuracy_m = null;
        stale(true);
      }
      show();
    });
    src.addEventListener("end", function () {
      box.setAttribute("data-ended", "true");
      src.close();
    });
    show();
    return state;
  }

  function render(el, spec) {
    var map = L.map(el, {preferCanvas: false, zoomSnap: 0.25});
    var overlays = {};
    spec.layers.forEach(function (ls) {
      var layer;
      if (ls.kind === "image") { layer = imageLayer(ls); }
      else if (ls.kind === "tiles") {
        layer = L.tileLayer(ls.url, {attribution: ls.attribution || "", maxZoom: ls.max_zoom || 19,
                                     subdomains: ls.subdomains || "abc"});
      }
      else { layer = vectorLayer(ls); }
      if (ls.visible !== false) { layer.addTo(map); }
      overlays[ls.name] = layer;
    });
    L.control.layers(null, overlays, {collapsed: false}).addTo(map);
    if (overlays.districts && overlays.districts.getLayers().length > 1) { zoomControl(overlays.districts).addTo(map); }
    L.control.scale({metric: true, imperial: false}).addTo(map);
    if (spec.legend && spec.legend.length) { legendControl(spec.legend).addTo(map); }
    var b = spec.bounds;
    if (b) { map.fitBounds(b, {padding: [12, 12]}); } else { map.setView([0, 0], 2); }
    var entry = {map: map, spec: spec, overlays: overlays, live: null};
    if (spec.live) { entry.live = live(map, spec.live, el); }
    maps.push(entry);
    return entry;
  }

  function start() {
    var blocks = document.querySelectorAll("script.dus-map-data");
    Array.prototype.forEach.call(blocks, function (s) {
      var el = document.getElementById(s.getAttribute("data-for"));
      render(el, JSON.parse(s.textContent));
    });
    document.body.setAttribute("data-maps-ready", String(maps.length));
  }

  if (document.readyState === "loading") { document.addEventListener("DOMContentLoaded", start); }
  else { start(); }
})();
