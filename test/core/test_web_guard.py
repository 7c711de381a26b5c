"""The pages refuse other sites: a rebound Host, a cross-origin request, a form post."""
import asyncio
import shutil

import pytest
from aiohttp.test_utils import TestClient, TestServer

from overlay_nodes.console import ConsoleState, make_app as console_app
from overlay_nodes.init_tool import InitSession, load_keyframe
from overlay_nodes.init_tool.web import make_app as init_app
from overlay_nodes.webguard import allowed_hosts


def _run(app, requests):
    async def go():
        client = TestClient(TestServer(app))
        await client.start_server()
        try:
            out = []
            for method, path, kwargs in requests:
                r = await client.request(method, path, **kwargs)
                out.append((r.status, await r.text() if r.status >= 400 else ''))
            return out, client.port
        finally:
            await client.close()
    return asyncio.run(go())


@pytest.fixture()
def case_copy(small_surgery, tmp_path):
    bag, case, _ = small_surgery
    shutil.copytree(case.parent, tmp_path / 'case')
    rgb, camera = load_keyframe(bag, 0)
    return InitSession(rgb, camera, 0, tmp_path / 'case' / case.name), tmp_path / 'case' / \
        case.name


def test_the_init_page_refuses_a_foreign_site_and_keeps_the_case_file(case_copy):
    session, path = case_copy
    before = path.read_bytes()
    save = {'op': 'save'}

    async def build():
        return init_app(session)
    app = asyncio.run(build())
    evil = 'http://evil.example'
    (plain, cross, rebound, view_rebound), _ = _run(app, [
        # A form or no-cors fetch from another site: text/plain, foreign Origin.
        ('POST', '/api/op', dict(data='{"op": "save"}', headers={
            'Content-Type': 'text/plain', 'Origin': evil})),
        ('POST', '/api/op', dict(json=save, headers={'Origin': evil})),
        ('POST', '/api/op', dict(json=save, headers={'Host': 'evil.example:8081'})),
        ('GET', '/view.jpg', dict(headers={'Host': 'evil.example:8081'})),
    ])
    assert plain[0] == 403 and 'cross-origin' in plain[1]
    assert cross[0] == 403 and rebound[0] == 403 and 'evil.example' in rebound[1]
    assert view_rebound[0] == 403
    assert path.read_bytes() == before
    # Without an Origin, a form's content type is refused too.
    (form,), _ = _run(asyncio.run(build()), [
        ('POST', '/api/op', dict(data='op=save', headers={
            'Content-Type': 'application/x-www-form-urlencoded'}))])
    assert form[0] == 415
    assert path.read_bytes() == before


def test_the_init_page_takes_its_own_pages_operations(case_copy):
    session, path = case_copy
    before = path.read_bytes()

    async def build():
        return init_app(session)
    (ok,), _ = _run(asyncio.run(build()), [
        ('POST', '/api/op', dict(json={'op': 'translate', 'du': 5}))])
    assert ok[0] == 200
    (same,), _ = _run(asyncio.run(build()), [("GET", "/api/state", {})])
    assert same[0] == 200 and path.read_bytes() == before


def test_the_console_answers_only_its_own_addresses():
    async def build():
        return console_app(ConsoleState(), wait_s=0.1)
    (rebound, cross, own), _ = _run(asyncio.run(build()), [
        ('GET', '/status.json', dict(headers={'Host': 'evil.example:8080'})),
        ('GET', '/status.json', dict(headers={'Origin': 'http://evil.example:8080'})),
        ('GET', '/status.json', dict(headers={'Host': 'localhost:8080'})),
    ])
    assert rebound[0] == 403 and cross[0] == 403 and own[0] == 200


def test_the_allowed_hosts_follow_the_address_served():
    assert {'127.0.0.1', 'localhost', '::1'} <= allowed_hosts('127.0.0.1')
    assert allowed_hosts('192.168.5.7') == {'192.168.5.7'}
    assert 'localhost' in allowed_hosts('0.0.0.0') and 'evil.example' not in \
        allowed_hosts('0.0.0.0')
