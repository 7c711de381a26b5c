"""The key-frame initialisation page in headless Chromium: align, draw, save, run."""
import os
import shutil
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from overlay_nodes.case import load_case
from overlay_nodes.evaluation.runs import read_run

pytestmark = pytest.mark.graph


def test_align_draw_and_save_make_a_case_the_graph_runs(small_surgery, tmp_path, browser,
                                                        free_port, wait_for):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.keys import Keys
    bag, case, spec = small_surgery
    shutil.copytree(case.parent, tmp_path / 'case')
    work = tmp_path / 'case' / case.name
    original = load_case(case)
    port = free_port
    log = open(tmp_path / 'init.log', 'w')
    server = subprocess.Popen([sys.executable, '-m', 'overlay_nodes.nodes.init_page', '--bag',
                               str(bag), '--case', str(work), '--port', str(port)],
                              stdout=log, stderr=subprocess.STDOUT)
    url = f'http://127.0.0.1:{port}/'
    driver = browser
    try:
        def up():
            try:
                return urllib.request.urlopen(url + 'api/state', timeout=1).status == 200
            except OSError:
                return False
        wait_for(up, 60, 'overlay-init to serve')
        driver.get(url)
        version = lambda: int(driver.execute_script('return document.body.dataset.version || -1'))
        wait_for(lambda: version() >= 0, 20, 'the page state')

        def act(do):
            before = version()
            do()
            wait_for(lambda: version() > before, 20, 'the page to update')

        # Alignment: the arrows slide the model; out and back leaves it where it was.
        body = driver.find_element('tag name', 'body')
        for key in [Keys.ARROW_RIGHT] * 3 + [Keys.ARROW_LEFT] * 3:
            act(lambda: body.send_keys(key))
        # Draw: clear the old cue, start a closed one, click its points on the image.
        act(lambda: driver.find_element('id', 'clear').click())
        driver.find_element('id', 'closed').click()
        act(lambda: driver.find_element('id', 'newcue').click())
        driver.find_element('id', 'draw').click()
        img = driver.find_element('id', 'view')
        natural = driver.execute_script('return arguments[0].naturalWidth', img)
        w, h = img.rect['width'], img.rect['height']
        k = w / natural
        for u, v in original.cues[0].points_px:
            act(lambda: ActionChains(driver).move_to_element_with_offset(
                img, (u + 0.5) * k - w / 2, (v + 0.5) * k - h / 2).click().perform())
        # A click off the organ is refused with a visible message.
        act(lambda: ActionChains(driver).move_to_element_with_offset(
            img, -w / 2 + 3, -h / 2 + 3).click().perform())
        assert 'misses' in driver.find_element('id', 'message').text
        act(lambda: driver.find_element('id', 'save').click())
        assert 'saved' in driver.find_element('id', 'message').text
        if os.environ.get('OVERLAY_SCREENSHOTS'):
            driver.save_screenshot(str(Path(os.environ['OVERLAY_SCREENSHOTS']) / 'init.png'))
    finally:
        server.terminate()
        server.wait(timeout=20)
        log.close()

    saved = load_case(work)
    np.testing.assert_allclose(saved.keyframe_T_cam_model, original.keyframe_T_cam_model,
                               atol=1e-9)
    assert saved.cues[0].closed
    # Clicks land on whole screen pixels: within a pixel of the intended image points.
    assert np.abs(saved.cues[0].points_px - original.cues[0].points_px).max() < 1.5
    proc = subprocess.run([sys.executable, '-m', 'overlay_nodes.launcher.cli', '--bag', str(bag),
                           '--case', str(work), '--record', str(tmp_path / 'rec'),
                           '--log-dir', str(tmp_path / 'logs'),
                           '--rate', '0.5'],      # the case is checked, not the machine
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    run = read_run(tmp_path / 'rec')
    assert sum(f.T_est is not None for f in run.frames) >= 0.9 * spec.num_frames
