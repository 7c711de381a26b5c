"""The initialisation page (aiohttp) and the small API it calls, usable headless.

``GET /`` the page; ``GET /view.jpg`` the key frame with the model and cues;
``GET /api/state``; ``POST /api/op`` with JSON ``{"op": ..., ...}``, one of
``rotate {dx, dy}``, ``roll {degrees}``, ``translate {du, dv}``, ``depth {factor}``,
``new_cue {closed, width_px}``, ``add_point {u, v}``, ``undo``, ``clear``, ``save``;
every answer is the new state (``message`` says why a point or a save was refused).
"""
from __future__ import annotations

import asyncio

import cv2
from aiohttp import web

from ..errors import OverlayError
from ..webguard import guard
from .session import InitSession

__all__ = ['make_app', 'PAGE']

PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>overlay init: key frame</title>
<style>
 body { margin: 0; background: #151515; color: #eee; font: 14px system-ui, sans-serif;
        display: flex; }
 #left { flex: 1; } #panel { width: 330px; padding: .7em; background: #222; }
 img { max-width: 100%; display: block; cursor: crosshair; user-select: none; }
 button, label { margin: .2em .2em .2em 0; }
 .on { background: #2e7d32; color: white; }
 #message { color: #ff8a80; min-height: 1.2em; } .warn { color: #ffd54f; }
 kbd { background: #333; padding: 0 .3em; border-radius: .2em; }
</style></head><body>
<div id="left"><img id="view" draggable="false" alt="key frame"></div>
<div id="panel">
 <div><button id="align" class="on">Align model</button>
      <button id="draw">Draw cue</button></div>
 <div><button id="newcue">New cue</button>
      <label><input type="checkbox" id="closed"> closed</label>
      <button id="undo">Undo</button><button id="clear">Clear cues</button></div>
 <div><button id="save">Save case</button></div>
 <p id="message"></p>
 <div id="cues"></div>
 <p>Align: drag to turn, <kbd>shift</kbd>+drag or arrows to move, wheel or
 <kbd>W</kbd>/<kbd>S</kbd> for depth, <kbd>Q</kbd>/<kbd>E</kbd> to roll.
 Draw: click points along the cue on the organ.</p>
 <pre id="pose"></pre>
</div>
<script>
let mode = 'align', state = null, drag = null;
const img = document.getElementById('view');
async function op(body) {
  const r = await fetch('api/op', {method: 'POST', body: JSON.stringify(body),
                                   headers: {'Content-Type': 'application/json'}});
  show(await r.json());
}
function show(s) {
  state = s;
  img.src = `view.jpg?v=${s.version}`;
  const msg = document.getElementById('message');
  msg.textContent = s.message;
  msg.style.color = s.message.startsWith('saved') ? '#a5d6a7' : '#ff8a80';
  document.getElementById('pose').textContent =
    'T_cam_model\\n' + s.T_cam_model.map(r => r.map(x => x.toFixed(4)).join(' ')).join('\\n');
  const el = document.getElementById('cues'); el.innerHTML = '';
  s.cues.forEach(c => {
    const d = document.createElement('div');
    const miss = c.hits.filter(h => !h).length;
    d.innerHTML = `<b>${c.name}</b> ${c.points_px.length} points` +
      (c.closed ? ' (closed)' : '') + (miss ? ` <span class="warn">${miss} miss</span>` : '') +
      c.warnings.map(w => `<div class="warn">${w}</div>`).join('');
    d.className = 'cue'; el.appendChild(d);
  });
  document.body.dataset.version = s.version;
}
function pixel(e) {
  const r = img.getBoundingClientRect();
  return [(e.clientX - r.left) * img.naturalWidth / r.width - 0.5,
          (e.clientY - r.top) * img.naturalHeight / r.height - 0.5];
}
function setMode(m) {
  mode = m;
  document.getElementById('align').className = m === 'align' ? 'on' : '';
  document.getElementById('draw').className = m === 'draw' ? 'on' : '';
}
document.getElementById('align').onclick = () => setMode('align');
document.getElementById('draw').onclick = () => setMode('draw');
document.getElementById('newcue').onclick = () =>
  op({op: 'new_cue', closed: document.getElementById('closed').checked});
document.getElementById('undo').onclick = () => op({op: 'undo'});
document.getElementById('clear').onclick = () => op({op: 'clear'});
document.getElementById('save').onclick = () => op({op: 'save'});
img.addEventListener('mousedown', e => {
  if (mode === 'draw') { const [u, v] = pixel(e); op({op: 'add_point', u, v}); return; }
  drag = {x: e.clientX, y: e.clientY, shift: e.shiftKey};
});
window.addEventListener('mouseup', e => {
  if (!drag) return;
  const k = img.naturalWidth / img.getBoundingClientRect().width;
  const dx = (e.clientX - drag.x) * k, dy = (e.clientY - drag.y) * k;
  if (dx || dy) op(drag.shift ? {op: 'translate', du: dx, dv: dy} : {op: 'rotate', dx, dy});
  drag = null;
});
img.addEventListener('wheel', e => {
  e.preventDefault(); op({op: 'depth', factor: e.deltaY > 0 ? 1.03 : 1 / 1.03});
});
window.addEventListener('keydown', e => {
  const keys = {ArrowLeft: {op: 'translate', du: -5, dv: 0},
                ArrowRight: {op: 'translate', du: 5, dv: 0},
                ArrowUp: {op: 'translate', du: 0, dv: -5},
                ArrowDown: {op: 'translate', du: 0, dv: 5},
                w: {op: 'depth', factor: 1 / 1.02}, s: {op: 'depth', factor: 1.02},
                q: {op: 'roll', degrees: -2}, e: {op: 'roll', degrees: 2}};
  if (keys[e.key]) { e.preventDefault(); op(keys[e.key]); }
});
fetch('api/state').then(r => r.json()).then(show);
</script></body></html>
"""

_OPS = {
    'rotate': lambda s, a: s.rotate(float(a.get('dx', 0)), float(a.get('dy', 0))),
    'roll': lambda s, a: s.roll(float(a['degrees'])),
    'translate': lambda s, a: s.translate(float(a.get('du', 0)), float(a.get('dv', 0))),
    'depth': lambda s, a: s.depth(float(a['factor'])),
    'new_cue': lambda s, a: s.new_cue(closed=bool(a.get('closed', False)),
                                      width_px=float(a.get('width_px', 10.0))),
    'add_point': lambda s, a: s.add_point(float(a['u']), float(a['v'])),
    'undo': lambda s, a: s.undo_point(),
    'clear': lambda s, a: s.clear_cues(),
    'save': lambda s, a: s.save(),
}


def make_app(session: InitSession, *, host: str = '127.0.0.1') -> web.Application:
    """The aiohttp application driving ``session`` (operations run one at a time), served
    on ``host`` and refusing other sites' requests (:mod:`..webguard`)."""
    app = web.Application(middlewares=[guard(host)])
    lock = asyncio.Lock()

    async def page(_request):
        return web.Response(text=PAGE, content_type='text/html')

    async def view(_request):
        async with lock:
            rgb = session.render()
        ok, jpeg = cv2.imencode('.jpg', cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                [cv2.IMWRITE_JPEG_QUALITY, 88])
        return web.Response(body=jpeg.tobytes(), content_type='image/jpeg',
                            headers={'Cache-Control': 'no-store'})

    async def state(_request):
        async with lock:
            return web.json_response(session.state())

    async def operate(request):
        try:
            body = await request.json()
            fn = _OPS[body['op']]
        except (ValueError, KeyError, TypeError):
            raise web.HTTPBadRequest(text=f'expected {{"op": one of {sorted(_OPS)}}}') \
                from None
        async with lock:
            try:
                fn(session, body)
            except (OverlayError, KeyError, TypeError, ValueError) as exc:
                session.refuse(str(exc))
            return web.json_response(session.state())

    app.add_routes([web.get('/', page), web.get('/view.jpg', view),
                    web.get('/api/state', state), web.post('/api/op', operate)])
    return app
