"""The console's state and web app, without ROS: newest frame wins, long poll, latency."""
import asyncio
import threading

from aiohttp.test_utils import TestClient, TestServer

from overlay_nodes.console import ConsoleState, make_app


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
