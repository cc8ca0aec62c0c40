"""Drives `coordinator serve` in headless Chromium (Selenium + chromedriver):
drags the beam across a camera's view and the projector spot across the dual
image, and writes what the page showed, with what it asked for, as JSON.

usage: drive_serve.py URL OUT.json
Chromium and chromedriver: Debian's /usr/bin/chromium, /usr/bin/chromedriver
(or $CHROMIUM, $CHROMEDRIVER).
"""
import json
import os
import sys
import time

from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.action_chains import ActionChains
from selenium.webdriver.common.by import By

url, out = sys.argv[1], sys.argv[2]
opts = webdriver.ChromeOptions()
opts.binary_location = os.environ.get("CHROMIUM", "/usr/bin/chromium")
for a in ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
          "--window-size=1400,1200"]:
    opts.add_argument(a)
service = Service(os.environ.get("CHROMEDRIVER", "/usr/bin/chromedriver"))
driver = webdriver.Chrome(service=service, options=opts)


def js(expr):
    return driver.execute_script("return " + expr)


def wait_for(cond, what, timeout=30.0):
    t = time.time()
    while time.time() - t < timeout:
        if js(cond):
            return
        time.sleep(0.02)
    err = js("document.getElementById('error').textContent")
    raise SystemExit(f"timed out waiting for {what}: the page's error line: {err!r}")


def settled(version, timeout=30.0):
    """Waits until the image `version` counts stops changing; returns seconds
    from the call to its last change."""
    t0 = time.time()
    last, changed = js(version), time.time()
    while time.time() - t0 < timeout:
        time.sleep(0.02)
        v = js(version)
        if v != last:
            last, changed = v, time.time()
        elif time.time() - changed > 0.5:
            return changed - t0
    raise SystemExit(f"{version} never settled")


def canvas_sum(cid):
    return js(f"""(() => {{ const c = document.getElementById('{cid}');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let s = 0; for (let i = 0; i < d.length; i += 4) s += d[i] + d[i+1] + d[i+2]; return s; }})()""")


def snapshot():
    return {
        "dual_request": js("dp.dualRequest"),
        "dual": js("dp.lastDual"),
        "dual_canvas_sum": canvas_sum("dual"),
        "primal_request": js("dp.primalRequest"),
        "primal": js("dp.lastPrimal"),
        "view_canvas_sum": canvas_sum("view"),
    }


def drag(cid, frm, to, steps=8):
    """Drags from fraction `frm` to fraction `to` of the canvas (0..1, 0..1)."""
    el = driver.find_element(By.ID, cid)
    w, h = el.size["width"], el.size["height"]
    x0, y0 = (frm[0] - 0.5) * w, (frm[1] - 0.5) * h
    a = ActionChains(driver, duration=20)
    a.move_to_element_with_offset(el, int(x0), int(y0)).click_and_hold()
    for i in range(1, steps + 1):
        a.move_by_offset(int((to[0] - frm[0]) * w / steps), int((to[1] - frm[1]) * h / steps))
    a.release().perform()


try:
    driver.get(url)
    wait_for("window.dp && dp.dualVersion >= 1 && dp.primalVersion >= 1", "the first images")
    settled("dp.dualVersion")
    result = {"start": snapshot()}
    # The beam: from the upper left of camera 0's view to the lower right.
    drag("view", (0.25, 0.3), (0.7, 0.65))
    result["beam_update_s"] = settled("dp.dualVersion")
    result["after_beam"] = snapshot()
    # The projector spot, dragged across the dual image: the primal view changes.
    drag("dual", (0.3, 0.3), (0.6, 0.55))
    result["spot_update_s"] = settled("dp.primalVersion")
    result["after_spot"] = snapshot()
    result["error_line"] = js("document.getElementById('error').textContent")
    with open(out, "w") as f:
        json.dump(result, f)
finally:
    driver.quit()
