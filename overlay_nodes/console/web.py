"""The console's web page (aiohttp): the newest overlay frame, the state, fps and latency.

``GET /`` the page; ``GET /frame.jpg?after=N`` the newest frame once it is newer than
frame N (long poll, at most ``wait_s``; 204 if none came), with ``X-Frame-Index`` and
``X-Stamp-Ns``; ``GET /status.json`` the state. The page asks for the next frame only
after showing the current one, so a slow browser gets the newest frame, never a backlog.

With ``layer`` the frame is the camera's, and ``GET /layer?index=N`` gives frame N's layer
(while it is among the last few): a little-endian uint32 length, that many bytes of JSON
(:func:`..render.layer.layer_json`), then the fill's rgba8 bytes. The page lays it over
the frame on a canvas: the fill stretched over its box, the outlines, the status line.
"""
from __future__ import annotations

import asyncio
import json

from aiohttp import web

from ..webguard import guard
from .state import ConsoleState

__all__ = ['make_app', 'page', 'PAGE']

PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>overlay console</title>
<style>
 body { margin: 0; background: #111; color: #eee; font: 15px system-ui, sans-serif; }
 header { display: flex; gap: 1.5em; padding: .5em 1em; align-items: baseline; }
 #state { font-weight: bold; padding: .1em .6em; border-radius: .3em; }
 .REGISTERED { background: #1b5e20; } .DEGRADED { background: #8d6e00; }
 .LOST, .INITIALISING, .NODATA { background: #8e1b1b; }
 main { display: flex; justify-content: center; }
 #view { max-width: 100vw; max-height: calc(100vh - 3em); }
</style></head><body>
<header><span id="state" class="NODATA">NO DATA</span><span id="method"></span>
<span>fps <b id="fps">-</b></span>
<span>latency <b id="latency">-</b> ms (p95 <b id="latency95">-</b>)</span>
<span>frames <b id="shown">0</b></span><span id="message"></span></header>
<main>@VIEW@</main>
<script>
let last = 0, shown = 0;
async function frames() {
  for (;;) {
    try {
      const r = await fetch(`frame.jpg?after=${last}`, {cache: 'no-store'});
      if (r.status === 200) {
        last = Number(r.headers.get('X-Frame-Index'));
        await show(await r.blob(), last);
        document.getElementById('shown').textContent = ++shown;
        const view = document.getElementById('view');
        view.dataset.index = last;
        view.dataset.stamp = r.headers.get('X-Stamp-Ns');
      }
    } catch (e) { await new Promise(ok => setTimeout(ok, 500)); }
  }
}
async function status() {
  for (;;) {
    try {
      const s = await (await fetch('status.json', {cache: 'no-store'})).json();
      const el = document.getElementById('state');
      el.textContent = s.state; el.className = s.state.replace(' ', '');
      document.getElementById('method').textContent = s.method;
      document.getElementById('fps').textContent = s.fps.toFixed(1);
      const ms = v => v === null ? '-' : v.toFixed(0);
      document.getElementById('latency').textContent = ms(s.latency_p50_ms);
      document.getElementById('latency95').textContent = ms(s.latency_p95_ms);
      document.getElementById('message').textContent = s.message;
    } catch (e) {}
    await new Promise(ok => setTimeout(ok, 250));
  }
}
@SHOW@
frames(); status();
</script></body></html>
"""

# The composited overlay: the JPEG shown as it is.
_SHOW_JPEG = """async function show(blob, index) {
  const url = URL.createObjectURL(blob);
  const img = document.getElementById('view');
  await new Promise(ok => { img.onload = ok; img.onerror = ok; img.src = url; });
  URL.revokeObjectURL(url);
}"""

# The camera's frame with its layer laid over it, as the compositor would draw it.
_SHOW_LAYER = """const view = document.getElementById('view'), ctx = view.getContext('2d');
const AA_WIDENING_PX = 1.5;
async function layerOf(index) {
  const r = await fetch(`layer?index=${index}`, {cache: 'no-store'});
  if (r.status !== 200) return [null, null];
  const buf = await r.arrayBuffer();
  const n = new DataView(buf).getUint32(0, true);
  const layer = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  let fill = null;
  if (layer.drawn && layer.fill_width > 0) {
    const px = new Uint8ClampedArray(buf, 4 + n, 4 * layer.fill_width * layer.fill_height);
    fill = await createImageBitmap(new ImageData(px, layer.fill_width, layer.fill_height));
  }
  return [layer, fill];
}
function statusBar(w, h, text, ok) {
  const bar = Math.max(22, Math.floor(h / 24));
  ctx.fillStyle = ok ? 'rgb(20,20,20)' : 'rgb(150,0,0)';
  ctx.fillRect(0, 0, w, bar + 1);
  ctx.fillStyle = 'white';
  ctx.font = `${Math.round(bar * 0.62)}px sans-serif`;
  ctx.fillText(text, 8, Math.round(bar * 0.72));
  if (!ok) {
    const t = Math.max(4, Math.floor(h / 120));
    ctx.strokeStyle = 'rgb(220,0,0)'; ctx.lineWidth = t;
    ctx.strokeRect(t / 2, t / 2, w - t, h - t);
  }
}
async function show(blob, index) {
  const [frame, [layer, fill]] = await Promise.all([createImageBitmap(blob), layerOf(index)]);
  if (view.width !== frame.width || view.height !== frame.height) {
    view.width = frame.width; view.height = frame.height;
  }
  ctx.globalAlpha = 1;
  ctx.drawImage(frame, 0, 0);
  if (layer === null) return;
  if (fill !== null) {
    const [x, y, w, h] = layer.box;
    ctx.imageSmoothingEnabled = true;
    ctx.drawImage(fill, x, y, w, h);
  }
  // OpenCV draws an anti-aliased line of thickness t wider than t: the same width here.
  // Its pixel centres are at integers, a canvas's at halves.
  ctx.lineWidth = layer.outline_width + AA_WIDENING_PX; ctx.lineJoin = 'round';
  for (const o of layer.outlines) {
    const p = o.points, [r, g, b, a] = o.color;
    ctx.strokeStyle = `rgb(${255 * r},${255 * g},${255 * b})`;
    ctx.globalAlpha = a;
    ctx.beginPath();
    ctx.moveTo(p[0] + 0.5, p[1] + 0.5);
    for (let i = 2; i < p.length; i += 2) ctx.lineTo(p[i] + 0.5, p[i + 1] + 0.5);
    if (o.closed) ctx.closePath();
    ctx.stroke();
  }
  ctx.globalAlpha = 1;
  statusBar(view.width, view.height, layer.text, layer.ok);
}"""


def page(layer: bool = False) -> str:
    """The page: the composited overlay, or the camera's frame with its layer."""
    view = ('<canvas id="view"></canvas>' if layer else
            '<img id="view" alt="waiting for the overlay">')
    return (PAGE.replace('@VIEW@', view)
            .replace('@SHOW@', _SHOW_LAYER if layer else _SHOW_JPEG))


def make_app(state: ConsoleState, *, wait_s: float = 2.0, host: str = '127.0.0.1',
             layer: bool = False) -> web.Application:
    """The aiohttp application serving ``state`` on ``host``, refusing other sites'
    requests (:mod:`..webguard`); with ``layer``, the page lays each frame's layer over
    it. Create it inside the running loop."""
    app = web.Application(middlewares=[guard(host)])
    loop = asyncio.get_running_loop()
    changed = asyncio.Condition()

    async def notify():
        async with changed:
            changed.notify_all()

    state.subscribe(lambda: asyncio.run_coroutine_threadsafe(notify(), loop))

    html = page(layer)

    async def index(_request):
        return web.Response(text=html, content_type='text/html')

    async def frame(request):
        try:
            after = int(request.query.get('after', '0'))
        except ValueError:
            raise web.HTTPBadRequest(text='after must be an integer') from None
        current = state.frame()
        if current is None or current.index <= after:
            try:
                async with changed:
                    await asyncio.wait_for(changed.wait_for(
                        lambda: (f := state.frame()) is not None and f.index > after), wait_s)
            except asyncio.TimeoutError:
                return web.Response(status=204)
            current = state.frame()
        return web.Response(body=current.jpeg, content_type='image/jpeg', headers={
            'X-Frame-Index': str(current.index), 'X-Stamp-Ns': str(current.stamp_ns),
            'Cache-Control': 'no-store'})

    async def layer_of(request):
        try:
            wanted = int(request.query.get('index', ''))
        except ValueError:
            raise web.HTTPBadRequest(text='index must be an integer') from None
        current = state.frame(wanted)
        if current is None or current.layer is None:
            raise web.HTTPNotFound(text=f'no layer for frame {wanted} (only the last few '
                                        'are kept)')
        text = json.dumps(current.layer).encode()
        return web.Response(body=len(text).to_bytes(4, 'little') + text + current.fill,
                            content_type='application/octet-stream',
                            headers={'Cache-Control': 'no-store'})

    async def status(_request):
        return web.json_response(state.snapshot(), headers={'Cache-Control': 'no-store'})

    app.add_routes([web.get('/', index), web.get('/frame.jpg', frame),
                    web.get('/layer', layer_of), web.get('/status.json', status)])
    return app
