window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var ok = imgs.filter(function (i) { return i.complete && i.naturalWidth > 0; });
  imgs.forEach(function (i) { i.setAttribute('data-natural-width', i.naturalWidth); });
  document.body.setAttribute('data-images-loaded', ok.length + '/' + imgs.length);
});
