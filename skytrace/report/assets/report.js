// skytrace report gallery: sort and filter the clip cards already in the page.
// Reads only data-* attributes (set by the report, escaped); writes only textContent.
(function () {
  "use strict";
  var gallery = document.getElementById("gallery");
  if (!gallery) return;
  var cards = Array.prototype.slice.call(gallery.querySelectorAll(".card"));
  var $ = function (id) { return document.getElementById(id); };
  var controls = ["sort", "descending", "category", "class", "min-confidence", "search"];
  var num = function (card, key) {
    var v = parseFloat(card.getAttribute("data-" + key));
    return isNaN(v) ? -Infinity : v;
  };
  function update() {
    var key = $("sort").value;
    var sign = $("descending").checked ? -1 : 1;
    var category = $("category").value;
    var cls = $("class").value;
    var minConfidence = parseFloat($("min-confidence").value) || 0;
    var text = $("search").value.trim().toLowerCase();
    var shown = 0;
    var sorted = cards.slice().sort(function (a, b) {
      var d = num(a, key) - num(b, key);
      if (d === 0 || isNaN(d)) d = num(a, "clip") - num(b, "clip");
      return sign * d;
    });
    sorted.forEach(function (card) {
      var ok = (!category || card.getAttribute("data-category") === category) &&
        (!cls || card.getAttribute("data-class") === cls) &&
        num(card, "confidence") >= minConfidence &&
        (!text || card.getAttribute("data-text").indexOf(text) >= 0);
      card.hidden = !ok;
      if (ok) shown += 1;
      gallery.appendChild(card);
    });
    $("shown").textContent = shown + " of " + cards.length + " clips";
  }
  controls.forEach(function (id) {
    $(id).addEventListener(id === "search" || id === "min-confidence" ? "input" : "change", update);
  });
  update();
})();
