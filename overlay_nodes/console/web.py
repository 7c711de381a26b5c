"""The console's web page (aiohttp): the newest overlay frame, the state, fps and latency.

``GET /`` the page; ``GET /frame.jpg?after=N`` the newest frame once it is newer than
frame N (long poll, at most ``wait_s``; 204 if none came), with ``X-Frame-Index`` and
``X-Stamp-Ns``; ``GET /status.json`` the state. The page asks for the next frame only
after showing the current one, so a slow browser gets the newest frame, never a backlog.

With ``layer`` the frame is the camera's, and ``GET /layer?index=N`` gives frame N's layer
(while it is among the last few): a little-endian uint32 length, that many bytes of JSON
(:func:`..render.layer.layer_json`), then the fill's rgba8 bytes. The page lays it over
the frame on a canvas: the fill stretched over its box, the outlines, the status line.

With a second eye (a stereo scope), ``eye=1`` on either request names it; the page shows
both side by side, and ``status.json`` holds its fps and latency under ``second``.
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
 header { display: flex; gap: 1.5em; padding: .5em 1em; align-items: baseline;
          white-space: nowrap; overflow: hidden; }   /* one line: the views stay put */
 #message { overflow: hidden; text-overflow: ellipsis; min-width: 0; }
 #state { font-weight: bold; padding: .1em .6em; border-radius: .3em; }
 .REGISTERED { background: #1b5e20; } .DEGRADED { background: #8d6e00; }
 .LOST, .INITIALISING, .NODATA { background: #8e1b1b; }
 main { display: flex; justify-content: center; gap: 4px; }
 main > * { max-width: @WIDTH@; max-height: calc(100vh - 3em); }
</style></head><body>
<header><span id="state" class="NODATA">NO DATA</span><span id="method"></span>
<span>fps <b id="fps">-</b></span>
<span>latency <b id="latency">-</b> ms (p95 <b id="latency95">-</b>)</span>
<span>frames <b id="shown">0</b></span>@RIGHT_STATUS@<span id="message"></span></header>
<main>@VIEWS@</main>
<script>
let shown = 0;
const EYES = ['view', 'view_right'].slice(0, @EYES@);
async function frames(eye) {
  let last = 0;
  for (;;) {
    try {
      const r = await fetch(`frame.jpg?after=${last}&eye=${eye}`, {cache: 'no-store'});
      if (r.status === 200) {
        last = Number(r.headers.get('X-Frame-Index'));
        const view = document.getElementById(EYES[eye]);
        await show(view, await r.blob(), last, eye);
        if (eye === 0) document.getElementById('shown').textContent = ++shown;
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
      if (s.second) {
        document.getElementById('fps_right').textContent = s.second.fps.toFixed(1);
        document.getElementById('latency_right').textContent = ms(s.second.latency_p50_ms);
      }
    } catch (e) {}
    await new Promise(ok => setTimeout(ok, 250));
  }
}
@SHOW@
EYES.forEach((_, eye) => frames(eye)); status();
</script></body></html>
"""

# The composited overlay: the JPEG shown as it is.
_SHOW_JPEG = """async function show(img, blob, index, eye) {
  const url = URL.createObjectURL(blob);
  await new Promise(ok => { img.onload = ok; img.onerror = ok; img.src = url; });
  URL.revokeObjectURL(url);
}"""

# The camera's frame with its layer laid over it, as the compositor would draw it.
_SHOW_LAYER = """const AA_WIDENING_PX = 1.5;
async function layerOf(index, eye) {
  const r = await fetch(`layer?index=${index}&eye=${eye}`, {cache: 'no-store'});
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
function statusBar(ctx, w, h, text, ok) {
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
async function show(view, blob, index, eye) {
  const ctx = view.getContext('2d');
  const [frame, [layer, fill]] = await Promise.all([createImageBitmap(blob),
                                                    layerOf(index, eye)]);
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
  statusBar(ctx, view.width, view.height, layer.text, layer.ok);
}"""


def page(layer: bool = False, eyes: int = 1) -> str:
    """The page: the composited overlay, or the camera's frame with its layer; with two
    ``eyes``, a stereo scope's side by side."""
    views = ''.join(f'<canvas id="{name}"></canvas>' if layer else
                    f'<img id="{name}" alt="waiting for the overlay">'
                    for name in ('view', 'view_right')[:eyes])
    right = ('<span>second eye: fps <b id="fps_right">-</b>, latency '
             '<b id="latency_right">-</b> ms</span>') if eyes == 2 else ''
    return (PAGE.replace('@VIEWS@', views).replace('@EYES@', str(eyes))
            .replace('@RIGHT_STATUS@', right)
            .replace('@WIDTH@', '100vw' if eyes == 1 else 'calc(50vw - 2px)')
            .replace('@SHOW@', _SHOW_LAYER if layer else _SHOW_JPEG))


def make_app(state: ConsoleState, *, wait_s: float = 2.0, host: str = '127.0.0.1',
             layer: bool = False, second: ConsoleState | None = None) -> web.Application:
    """The aiohttp application serving ``state`` on ``host``, refusing other sites'
    requests (:mod:`..webguard`); with ``layer``, the page lays each frame's layer over
    it; with ``second``, a stereo scope's second eye is shown beside the first (its
    frames and layers with ``eye=1``). Create it inside the running loop."""
    app = web.Application(middlewares=[guard(host)])
    loop = asyncio.get_running_loop()
    changed = asyncio.Condition()
    eyes = [state] + ([second] if second is not None else [])

    async def notify():
        async with changed:
            changed.notify_all()

    for eye in eyes:
        eye.subscribe(lambda: asyncio.run_coroutine_threadsafe(notify(), loop))

    html = page(layer, len(eyes))

    def number(request, key: str, default: str | None = None) -> int:
        try:
            return int(request.query.get(key, default) if default is not None
                       else request.query[key])
        except (KeyError, ValueError):
            raise web.HTTPBadRequest(text=f'{key} must be an integer') from None

    def eye_of(request) -> ConsoleState:
        eye = number(request, 'eye', '0')
        if not 0 <= eye < len(eyes):
            raise web.HTTPNotFound(text=f'no eye {eye} (this console shows {len(eyes)})')
        return eyes[eye]

    async def index(_request):
        return web.Response(text=html, content_type='text/html')

    async def frame(request):
        after, shown = number(request, 'after', '0'), eye_of(request)
        current = shown.frame()
        if current is None or current.index <= after:
            try:
                async with changed:
                    await asyncio.wait_for(changed.wait_for(
                        lambda: (f := shown.frame()) is not None and f.index > after), wait_s)
            except asyncio.TimeoutError:
                return web.Response(status=204)
            current = shown.frame()
        return web.Response(body=current.jpeg, content_type='image/jpeg', headers={
            'X-Frame-Index': str(current.index), 'X-Stamp-Ns': str(current.stamp_ns),
            'Cache-Control': 'no-store'})

    async def layer_of(request):
        wanted, shown = number(request, 'index'), eye_of(request)
        current = shown.frame(wanted)
        if current is None or current.layer is None:
            raise web.HTTPNotFound(text=f'no layer for frame {wanted} (only the last few '
                                        'are kept)')
        text = json.dumps(current.layer).encode()
        return web.Response(body=len(text).to_bytes(4, 'little') + text + current.fill,
                            content_type='application/octet-stream',
                            headers={'Cache-Control': 'no-store'})

    async def status(_request):
        snapshot = state.snapshot()
        if second is not None:
            snapshot['second'] = second.snapshot()
        return web.json_response(snapshot, headers={'Cache-Control': 'no-store'})

    app.add_routes([web.get('/', index), web.get('/frame.jpg', frame),
                    web.get('/layer', layer_of), web.get('/status.json', status)])
    return app
