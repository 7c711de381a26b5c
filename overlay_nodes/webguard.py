"""The web pages' guard against other sites in the same browser.

In the operating room the console and the initialisation page run beside a browser that
visits other sites. Two attacks reach a server on the loopback address from such a site:
a form or ``fetch`` posted to it (cross-site request forgery: it could rewrite the case
file), and DNS rebinding (a foreign name that resolves to 127.0.0.1, so that the foreign
page may read the answers: the patient's video). So every request is checked, before any
handler runs:

- ``Host`` must name an address the server serves (its ``--host``, and the loopback names
  when it serves loopback or every interface): a rebound name is refused.
- ``Origin``, when the browser sends one, must be the page's own (same host and port as the
  request): a cross-origin request is refused.
- a state-changing request (anything but GET and HEAD) must be ``application/json``, which
  a plain HTML form cannot send and which makes a browser ask first (CORS preflight).

A refusal is 403 (415 for the content type) with a one-line reason.
"""
from __future__ import annotations

import ipaddress
import socket
from urllib.parse import urlsplit

from aiohttp import web

__all__ = ['allowed_hosts', 'guard']

_LOOPBACK = {'localhost', '127.0.0.1', '::1'}
_SAFE_METHODS = {'GET', 'HEAD'}


def allowed_hosts(host: str) -> frozenset[str]:
    """The host names a server bound to ``host`` answers to (lower case, no port)."""
    host = host.strip().strip('[]').lower()
    names = {host}
    wildcard = host in ('', '0.0.0.0', '::')
    try:
        loopback = wildcard or host == 'localhost' or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if loopback:
        names |= _LOOPBACK
    if wildcard:
        names.add(socket.gethostname().lower())
        try:
            names |= {info[4][0].lower() for info in socket.getaddrinfo(
                socket.gethostname(), None)}
        except OSError:
            pass
    return frozenset(names - {''})


def _split(netloc: str) -> tuple[str, str]:
    """(host, port) of ``host[:port]`` or ``[v6][:port]``, lower case."""
    parts = urlsplit('//' + netloc)
    try:
        port = str(parts.port or '')
    except ValueError:
        port = '?'
    return (parts.hostname or '').lower(), port


def guard(host: str):
    """An aiohttp middleware refusing requests from other sites (see the module)."""
    names = allowed_hosts(host)

    @web.middleware
    async def check(request: web.Request, handler):
        name, port = _split(request.headers.get('Host', ''))
        if name not in names:
            raise web.HTTPForbidden(text=f'refused: Host {name or "(none)"!r} is not an '
                                    'address this server serves')
        origin = request.headers.get('Origin')
        if origin is not None:
            scheme = urlsplit(origin).scheme
            o_name, o_port = _split(urlsplit(origin).netloc)
            if scheme not in ('http', 'https') or o_name not in names or o_port != port:
                raise web.HTTPForbidden(text=f'refused: cross-origin request from {origin}')
        if request.method not in _SAFE_METHODS and request.content_type != 'application/json':
            raise web.HTTPUnsupportedMediaType(text='refused: operations are sent as '
                                               'application/json')
        return await handler(request)

    return check
