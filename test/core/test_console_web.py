"""The console's state and web app, without ROS: newest frame wins, long poll, latency."""
import asyncio
import json
import threading

from aiohttp.test_utils import TestClient, TestServer

from overlay_nodes.console import ConsoleState, make_app
from overlay_nodes.console.state import LayerPairs


def test_state_keeps_the_newest_frame_and_measures_latency():
    s = ConsoleState()
    for i in range(5):
        s.on_input(i, 100.0 + i / 30)
        s.on_frame(i, b'jpeg%d' % i, 100.0 + i / 30 + 0.040)
    snap = s.snapshot()
    assert s.frame().index == 5 and s.frame().jpeg == b'jpeg4'
    assert abs(snap['fps'] - 30) < 0.1
    assert abs(snap['latency_ms'] - 40) < 0.01 and abs(snap['latency_p50_ms'] - 40) < 0.01
    s.on_status(3, state='REGISTERED', method='pnp', message='', registered=True)
    s.on_status(2, state='LOST', method='pnp', message='old', registered=False)
    assert s.snapshot()['state'] == 'REGISTERED'          # an older stamp does not win


def test_web_serves_newest_frame_long_polls_and_status():
    async def run():
        state = ConsoleState()
        client = TestClient(TestServer(make_app(state, wait_s=0.5)))
        await client.start_server()
        try:
            page = await client.get('/')
            assert page.status == 200 and 'frame.jpg' in await page.text()
            empty = await client.get('/frame.jpg?after=0')
            assert empty.status == 204                    # nothing yet: no stale frame
            for i in range(3):
                state.on_frame(i, b'f%d' % i, float(i))
            r = await client.get('/frame.jpg?after=0')
            assert await r.read() == b'f2' and r.headers['X-Frame-Index'] == '3'
            # A frame published from another thread during the long poll is delivered.
            threading.Timer(0.1, state.on_frame, (9, b'late', 9.0)).start()
            r = await client.get('/frame.jpg?after=3')
            assert r.status == 200 and await r.read() == b'late'
            bad = await client.get('/frame.jpg?after=x')
            assert bad.status == 400
            status = await (await client.get('/status.json')).json()
            assert status['frames'] == 4 and status['state'] == 'NO DATA'
        finally:
            await client.close()
    asyncio.run(run())


def test_frames_and_layers_pair_by_stamp_in_either_order():
    pairs = LayerPairs(keep=4)
    assert pairs.add_image(1, b'a') is None
    assert pairs.add_layer(1, {'n': 1}, b'f1', 5.0) == (1, b'a', {'n': 1}, b'f1', 5.0)
    assert pairs.add_layer(3, {'n': 3}, b'f3', 6.0) is None       # its frame comes later
    assert pairs.add_image(3, b'c') == (3, b'c', {'n': 3}, b'f3', 6.0)
    assert pairs.add_image(4, b'd') is None and pairs.add_image(5, b'e') is None
    assert pairs.add_layer(5, {'n': 5}, b'', 7.0)[1] == b'e'
    assert pairs.add_layer(4, {'n': 4}, b'', 8.0) is None          # older than one shown


def test_web_serves_a_frames_layer_beside_it():
    """In layer mode the page draws on a canvas and takes each frame's layer: its JSON and
    the fill's bytes after it; only the last few frames' layers are kept."""
    async def run():
        state = ConsoleState(keep=2)
        client = TestClient(TestServer(make_app(state, wait_s=0.5, layer=True)))
        await client.start_server()
        try:
            html = await (await client.get('/')).text()
            assert '<canvas id="view">' in html and 'layer?index=' in html
            layer = {'drawn': True, 'box': [1, 2, 3, 4], 'fill_width': 2, 'fill_height': 1,
                     'outlines': [], 'text': 'PNP | REGISTERED', 'ok': True}
            for i in range(3):
                state.on_frame(i, b'jpeg%d' % i, float(i), layer=layer, fill=b'\x01' * 8)
            r = await client.get('/layer?index=3')
            body = await r.read()
            n = int.from_bytes(body[:4], 'little')
            assert r.status == 200 and json.loads(body[4:4 + n]) == layer
            assert body[4 + n:] == b'\x01' * 8
            assert (await client.get('/layer?index=1')).status == 404    # no longer kept
            assert (await client.get('/layer?index=x')).status == 400
        finally:
            await client.close()
    asyncio.run(run())


def test_web_serves_a_second_eye_beside_the_first():
    async def run():
        left, right = ConsoleState(), ConsoleState()
        client = TestClient(TestServer(make_app(left, wait_s=0.2, second=right)))
        await client.start_server()
        try:
            html = await (await client.get('/')).text()
            assert 'id="view_right"' in html and 'fps_right' in html
            left.on_frame(1, b'left', 1.0)
            right.on_input(1, 1.0)
            right.on_frame(1, b'right', 1.05)
            assert await (await client.get('/frame.jpg?after=0')).read() == b'left'
            assert await (await client.get('/frame.jpg?after=0&eye=1')).read() == b'right'
            assert (await client.get('/frame.jpg?after=0&eye=2')).status == 404
            status = await (await client.get('/status.json')).json()
            assert status['frames'] == 1 and abs(status['second']['latency_ms'] - 50) < 0.1
            single = TestClient(TestServer(make_app(ConsoleState(), wait_s=0.2)))
            await single.start_server()
            try:
                assert (await single.get('/frame.jpg?after=0&eye=1')).status == 404
                assert 'id="view_right"' not in await (await single.get('/')).text()
            finally:
                await single.close()
        finally:
            await client.close()
    asyncio.run(run())
