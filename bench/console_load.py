"""The browser console under load: its own fps and latency readout beside the benchmark's.

The load benchmark's stream (default 1080p60, forth and back) through the graph, watched
by the benchmark's subscriber on ``overlay/layer`` and by ``overlay-console --layer`` shown
in a headless Chromium on this machine. Prints both readouts: the console's fps and
latency p50 / p95 (its page's numbers, sampled once a second after the warm-up) and the
frames the page drew per second.

    python bench/console_load.py --seconds 20
    python bench/console_load.py --width 1280 --height 720 --fps 30

Needs Debian's ``chromium`` and ``chromium-driver`` (``.ci/run`` installs them).
"""
from __future__ import annotations

import argparse
import json
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

from overlay_nodes import graph
from overlay_nodes.errors import OverlayError
from overlay_nodes.evaluation.load import format_load, make_load_bag
from overlay_nodes.launcher.load import run_load
from overlay_nodes.launcher.processes import graph_environment

ROOT = Path(__file__).resolve().parents[1]


def _browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    chromium, driver = shutil.which('chromium'), shutil.which('chromedriver')
    if not (chromium and driver):
        raise OverlayError('chromium and chromedriver are needed (Debian: chromium, '
                           'chromium-driver)')
    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for flag in ('--headless=new', '--no-sandbox', '--disable-gpu', '--no-first-run',
                 '--window-size=1100,750', '--disable-dev-shm-usage'):
        opts.add_argument(flag)
    return webdriver.Chrome(service=Service(driver), options=opts)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--out', default='out/console_load')
    p.add_argument('--seconds', type=float, default=20.0)
    p.add_argument('--width', type=int, default=1920)
    p.add_argument('--height', type=int, default=1080)
    p.add_argument('--fps', type=float, default=60.0)
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    url = f'http://127.0.0.1:{port}/'
    console = browser = None
    samples: list[dict] = []
    stop = threading.Event()
    try:
        bag, case = make_load_bag(ROOT / 'bags/default/bag', ROOT / 'bags/default/case/case.yaml',
                                  out / f'bag_{a.width}x{a.height}_{a.fps:g}_bounce',
                                  width=a.width, height=a.height, fps=a.fps, bounce=True)
        with open(out / 'console.log', 'w') as log:
            console = subprocess.Popen([sys.executable, '-m', 'overlay_nodes.nodes.console',
                                        '--layer', '--port', str(port)], stdout=log,
                                       stderr=subprocess.STDOUT, env=graph_environment())
        browser = _browser()
        for _ in range(100):
            try:
                urllib.request.urlopen(url + 'status.json', timeout=1)
                break
            except OSError:
                time.sleep(0.2)
        browser.get(url)
        started = time.monotonic()

        def sample():       # the page's own readout, once a second
            while not stop.wait(1.0):
                shown = browser.execute_script(
                    "return [document.getElementById('fps').textContent,"
                    " document.getElementById('latency').textContent,"
                    " document.getElementById('latency95').textContent,"
                    " document.getElementById('shown').textContent];")
                samples.append({'t': time.monotonic() - started, 'fps': shown[0],
                                'p50': shown[1], 'p95': shown[2], 'shown': int(shown[3])})
        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        result = run_load(bag, case, method='pnp', seconds=a.seconds, log_dir=out / 'logs',
                          output=graph.OVERLAY_LAYER,
                          progress=lambda m: print(m, file=sys.stderr))
        stop.set()
        sampler.join(timeout=5)
    except OverlayError as exc:
        print(f'console load benchmark failed: {exc}', file=sys.stderr)
        return 1
    finally:
        stop.set()
        if browser is not None:
            browser.quit()
        if console is not None:
            console.terminate()
            console.wait(timeout=20)
    print(format_load(result))
    # From the warm-up's end after the first frame shown to the last second frames came.
    streaming = [s for s in samples if s['shown'] > 0]
    last = max((s['t'] for s in streaming if s['shown'] > streaming[0]['shown']), default=0)
    settled = [s for s in streaming
               if streaming[0]['t'] + result['warm_up_s'] <= s['t'] <= last - 1.0]

    def median(key):
        values = [float(s[key]) for s in settled if s[key] not in ('', '-')]
        return round(float(np.median(values)), 1) if values else None
    drawn = ((settled[-1]['shown'] - settled[0]['shown']) / (settled[-1]['t'] - settled[0]['t'])
             if len(settled) > 1 else None)
    print(f"console readout (median of {len(settled)} samples): fps {median('fps')}, "
          f"latency p50 {median('p50')} ms, p95 {median('p95')} ms; the page drew "
          f"{drawn and round(drawn, 1)} frames/s")
    (out / 'console_load.json').write_text(json.dumps({'load': result, 'page': samples},
                                                      indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
