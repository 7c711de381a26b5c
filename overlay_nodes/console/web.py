"""The console's web page (aiohttp): the newest overlay frame, the state, fps and latency.

``GET /`` the page; ``GET /frame.jpg?after=N`` the newest frame once it is newer than
frame N (long poll, at most ``wait_s``; 204 if none came), with ``X-Frame-Index`` and
``X-Stamp-Ns``; ``GET /status.json`` the state. The page asks for the next frame only
after showing the current one, so a slow browser gets the newest frame, never a backlog.
"""
from __future__ import annotations

import asyncio

from aiohttp import web

from ..webguard import guard
from .state import ConsoleState

__all__ = ['make_app', 'PAGE']

PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>overlay console</title>
<style>
 body { margin: 0; background: #111; color: #eee; font: 15px system-ui, sans-serif; }
 header { display: flex; gap: 1.5em; padding: .5em 1em; align-items: baseline; }
 #state { font-weight: bold; padding: .1em .6em; border-radius: .3em; }
 .REGISTERED { background: #1b5e20; } .DEGRADED { background: #8d6e00; }
 .LOST, .INITIALISING, .NODATA { background: #8e1b1b; }
 main { display: flex; justify-content: center; }
 img { max-width: 100vw; max-height: calc(100vh - 3em); }
</style></head><body>
<header><span id="state" class="NODATA">NO DATA</span><span id="method"></span>
<span>fps <b id="fps">-</b></span>
<span>latency <b id="latency">-</b> ms (p95 <b id="latency95">-</b>)</span>
<span>frames <b id="shown">0</b></span><span id="message"></span></header>
<main><img id="view" alt="waiting for the overlay"></main>
<script>
let last = 0, shown = 0;
async function frames() {
  for (;;) {
    try {
      const r = await fetch(`frame.jpg?after=${last}`, {cache: 'no-store'});
      if (r.status === 200) {
        last = Number(r.headers.get('X-Frame-Index'));
        const url = URL.createObjectURL(await r.blob());
        const img = document.getElementById('view');
        await new Promise(ok => { img.onload = ok; img.onerror = ok; img.src = url; });
        URL.revokeObjectURL(url);
        document.getElementById('shown').textContent = ++shown;
        img.dataset.index = last;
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
frames(); status();
</script></body></html>
"""


def make_app(state: ConsoleState, *, wait_s: float = 2.0,
             host: str = '127.0.0.1') -> web.Application:
    """The aiohttp application serving ``state`` on ``host``, refusing other sites'
    requests (:mod:`..webguard`); create it inside the running loop."""
    app = web.Application(middlewares=[guard(host)])
    loop = asyncio.get_running_loop()
    changed = asyncio.Condition()

    async def notify():
        async with changed:
            changed.notify_all()

    state.subscribe(lambda: asyncio.run_coroutine_threadsafe(notify(), loop))

    async def page(_request):
        return web.Response(text=PAGE, content_type='text/html')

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

    async def status(_request):
        return web.json_response(state.snapshot(), headers={'Cache-Control': 'no-store'})

    app.add_routes([web.get('/', page), web.get('/frame.jpg', frame),
                    web.get('/status.json', status)])
    return app
