"""The console in a real browser: headless Chromium driven by Selenium (Debian's ``chromium``
and ``chromium-driver``, installed by ``make install``).

A person logs in, labels ten queued crops with the keyboard alone (y / n, then u to undo
and s to skip), sees the answers in the store and the counts move on the vocabulary page,
pushes the learned bundle from the fleet page and sees a real runtime's ack arrive there
(``a4d-edge run`` on the toy graph, which verifies the bundle against the peer's key and
its encoder fingerprint), and watches the Live page show that runtime's messages and
status on real camera frames. The test takes the four screenshots of ``docs/console.md``:
into the test's folder, and into docs/ only with ``A4D_UPDATE_DOCS=1`` (committed files
are not rewritten by every run). It reports the labelling rate and the page's latencies
(printed, and written to ``build/console_browser_timings.json``); speed is reported, not
asserted.

Without Chromium the test is skipped, with the reason; under ``make test``
(``A4D_REQUIRE_BROWSER=1``) it fails instead, saying how to install it.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import time
from pathlib import Path

import pytest

if os.environ.get("A4D_LEAN"):
    pytest.skip("the lean robot environment has no console extra", allow_module_level=True)

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
DRIVER = shutil.which("chromedriver")
NO_BROWSER = ("headless Chromium is not installed: install Debian's chromium and chromium-driver "
              "(sudo apt-get install chromium chromium-driver; `make install` does it when either is missing)")

from console_helpers import (
    LATE_NAME,
    PEOPLE_LABEL,
    TOKEN,
    CameraFeed,
    real_runtime,
    running_rig,
    wait,
)
from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.action_chains import ActionChains
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys
from selenium.webdriver.support.ui import WebDriverWait

from helpers.runtime import status
from helpers.wait import wait_until

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
N_LABELS = 10


def require_browser() -> None:
    """Skip without Chromium, with the reason; fail under ``make test`` (A4D_REQUIRE_BROWSER=1)."""
    if CHROMIUM and DRIVER:
        return
    missing = ", ".join(n for n, p in (("chromium", CHROMIUM), ("chromedriver", DRIVER)) if not p)
    if os.environ.get("A4D_REQUIRE_BROWSER") == "1":
        pytest.fail(f"{missing} not found, and make test requires the browser test. {NO_BROWSER}", pytrace=False)
    pytest.skip(f"{missing} not found. {NO_BROWSER}")


@pytest.fixture
def browser(tmp_path):
    require_browser()
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1320,900", "--force-device-scale-factor=1", "--no-first-run",
                "--disable-extensions", "--disable-background-networking", "--disable-sync",
                "--disable-component-update", "--disable-default-apps", f"--user-data-dir={tmp_path / 'chrome'}"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(DRIVER), options=opts)
    driver.set_page_load_timeout(20)
    try:
        yield driver
    finally:
        driver.quit()


def _until(driver, js: str, timeout: float = 10.0, what: str = ""):
    try:
        return WebDriverWait(driver, timeout, poll_frequency=0.01).until(lambda d: d.execute_script(js))
    except Exception as e:  # noqa: BLE001 - say what the page was waiting for
        raise AssertionError(f"the page never showed {what or js!r}: {type(e).__name__}") from None


def shot_dir(tmp_path: Path) -> Path:
    """docs/ with ``A4D_UPDATE_DOCS=1`` (to refresh the committed screenshots), else the test's folder."""
    if os.environ.get("A4D_UPDATE_DOCS") == "1":
        return DOCS
    out = tmp_path / "screenshots"
    out.mkdir(exist_ok=True)
    return out


def _shot(driver, out: Path, name: str) -> None:
    path = out / f"console_{name}.png"
    assert driver.save_screenshot(str(path)), f"no screenshot written to {path}"
    assert path.stat().st_size > 10_000, f"{path} is nearly empty"


SHOWN = ("const i = document.getElementById('crop');"
         "return i && i.dataset.key && i.complete && i.naturalWidth > 0 && !i.hidden ? i.dataset.key : null;")


def _shown_after(prev: str) -> str:
    """JS: the key of the crop on screen once it is loaded and is not ``prev``."""
    return f"if (document.getElementById('crop').dataset.key === {json.dumps(prev)}) return null; {SHOWN}"


def test_a_person_labels_by_keyboard_pushes_a_bundle_and_sees_the_fleet(tmp_path, browser):
    shots = shot_dir(tmp_path)
    # a real runtime on the toy graph that still runs v1 (restarted on its persisted bundle)
    with running_rig(tmp_path) as rig, real_runtime(rig) as rt:
        store, v2 = rig.peer.store, rig.peer.current
        assert v2.version == 2 and status(rt.session, "r1")["active"]["version"] == 1
        d = browser
        feed = None
        try:
            # ---------------------------------------------------------------- log in
            d.get(rig.url + "/label")
            assert "/login" in d.current_url
            d.find_element(By.ID, "who").send_keys("ana")
            d.find_element(By.ID, "secret").send_keys(TOKEN + Keys.ENTER)
            _until(d, "return location.pathname === '/label'", what="the label page after login")

            before = {n: sum(store.label_counts().get(n, {}).values()) for n in (PEOPLE_LABEL, LATE_NAME)}
            first = _until(d, SHOWN, what="the first crop")
            _shot(d, shots, "label")

            # ---------------------------------------------------------------- ten crops, keyboard only
            keys = ActionChains(d)
            answered: list[tuple[int, str, int]] = []
            step_ms: list[float] = []
            shown = first
            t_start = time.perf_counter()
            for _ in range(N_LABELS):
                crop_id, name = shown.split(":")
                value = rig.truth_of(int(crop_id), name)
                t0 = time.perf_counter()
                keys.send_keys("y" if value else "n").perform()
                nxt = _until(d, _shown_after(shown), what="the next crop")
                step_ms.append((time.perf_counter() - t0) * 1e3)
                answered.append((int(crop_id), name, value))
                shown = nxt
            _until(d, f"return window.a4dStats.saved === {N_LABELS}", what="every answer saved")
            elapsed = time.perf_counter() - t_start
            stats = d.execute_script("return window.a4dStats")
            assert stats["failed"] == 0 and not stats["errors"], stats["errors"]

            # the answers are in the store, as the human oracle, with who and when
            human = [lab for lab in store.labels() if lab.oracle == "human:ana"]
            assert sorted((lab.crop_id, lab.affordance, lab.value) for lab in human) == sorted(answered)
            assert all(lab.who == "ana" and lab.created_ns > 0 for lab in human)
            assert len({(c, n) for c, n, _ in answered}) == N_LABELS  # never the same question twice

            # u: the last answer is withdrawn and its crop comes back; answer it again; s skips
            last = answered[-1]
            keys.send_keys("u").perform()
            _until(d, f"return document.getElementById('crop').dataset.key === '{last[0]}:{last[1]}'",
                   what="the undone crop again")
            wait(lambda: len([x for x in store.labels() if x.oracle == "human:ana"]) == N_LABELS - 1, 10,
                 "the undo in the store")
            keys.send_keys("y" if last[2] else "n").perform()
            _until(d, f"return window.a4dStats.saved === {N_LABELS + 1}", what="the answer saved again")
            skipped = _until(d, SHOWN, what="a crop to skip")
            keys.send_keys("s").perform()
            _until(d, _shown_after(skipped), what="the crop after the skip")
            human = [lab for lab in store.labels() if lab.oracle == "human:ana"]
            assert len(human) == N_LABELS and sorted((x.crop_id, x.affordance, x.value) for x in human) == sorted(
                answered)

            # ---------------------------------------------------------------- the counts moved on the vocabulary page
            d.get(rig.url + "/vocabulary")
            for name in (PEOPLE_LABEL, LATE_NAME):
                n = sum(1 for _, a, _ in answered if a == name)
                shown_count = int(d.find_element(By.CSS_SELECTOR, f'span.labels[data-name="{name}"]').text)
                assert shown_count == before[name] + n, name
            _shot(d, shots, "vocabulary")

            # ---------------------------------------------------------------- push v2 from the page, see the ack
            d.get(rig.url + "/bundles")
            assert d.find_elements(By.ID, f"bundle-{v2.bundle_id}")
            assert not d.find_elements(By.ID, "robot-r1")
            d.find_element(By.ID, f"push-{v2.bundle_id}").click()
            _until(d, "const r = document.getElementById('robot-r1');"
                      "return r && r.textContent.includes('accepted v2') ? r.textContent : null;",
                   timeout=20, what="robot r1's ack of v2 on the fleet page")
            active = status(rt.session, "r1")["active"]  # the runtime itself runs the pushed bundle
            assert (active["id"], active["version"]) == (v2.bundle_id, 2)
            ack = store.fleet()["r1"]["last_ack"]  # the runtime's own a4d.ack/v1, as the peer stored it
            assert ack["accepted"] and ack["bundle_id"] == v2.bundle_id and ack["detail"].startswith("active:")
            assert "pushed bundle v2" in d.find_element(By.ID, "flash").text
            _shot(d, shots, "bundles")

            # ---------------------------------------------------------------- live: the runtime on camera frames
            feed = CameraFeed(rt.session, hz=5.0)
            d.get(rig.url + "/live")
            # the frame, the runtime's bundle (v2 now), and its own rates and p50 from its status
            caption = _until(
                d, "const f = document.getElementById('cam-r1-cam0'); const i = f && f.querySelector('img');"
                   "const t = f ? f.textContent : '';"
                   "return i && i.complete && i.naturalWidth > 0 && t.includes('bundle v2')"
                   " && /robot in \\d/.test(t) && /robot p50 \\d/.test(t) ? t : null;",
                timeout=25, what="robot r1's annotated frame with its status figures")
            def live_with_rates():  # the runtime's rates cover a window: on a busy machine the first may be 0
                got = json.loads(d.execute_script(
                    "return fetch('/api/live', {headers: {Accept: 'application/json'}}).then(r => r.text())"))
                st = got["cameras"][0]["status"] if len(got["cameras"]) == 1 else {}
                return got if st.get("in_hz", 0) > 0 and (st.get("latency_ms") or {}).get("p50", 0) > 0 else None

            live = wait_until(live_with_rates, 30, "the runtime's status with an input rate and a p50")
            (cam,) = live["cameras"]
            assert cam["bundle"]["id"] == v2.bundle_id and cam["names"] == list(v2.names)
            assert cam["status"]["in_hz"] > 0 and cam["status"]["latency_ms"]["p50"] > 0, cam["status"]
            assert cam["objects"], "the runtime's message has the detector's boxes"
            _shot(d, shots, "live")

            # ---------------------------------------------------------------- what was measured
            metrics = json.loads(d.execute_script(
                "return fetch('/api/metrics', {headers: {Accept: 'application/json'}}).then(r => r.text())"))
            save = metrics["latency"]["by_route"].get("POST /api/label", {})
            report = {
                "crops_labelled": N_LABELS,
                "crops_per_s": round(N_LABELS / elapsed, 2),
                "key_to_next_crop_ms_median": round(statistics.median(step_ms), 1),
                "key_to_next_crop_ms_max": round(max(step_ms), 1),
                "page_save_ms_median": round(statistics.median(stats["save_ms"]), 1),
                "page_queue_fetch_ms_median": round(statistics.median(stats["queue_ms"]), 1),
                "server_label_post_ms_median": save.get("median_ms"),
                "server_request_ms_median": metrics["latency"]["median_ms"],
                "server_requests": metrics["latency"]["n"],
                "live_caption": " | ".join(caption.split("\n"))[:300],
            }
            out = ROOT / "build" / "console_browser_timings.json"
            out.parent.mkdir(exist_ok=True)
            out.write_text(json.dumps(report, indent=2) + "\n")
            print("\nconsole browser timings:", json.dumps(report))
        finally:
            if feed is not None:
                feed.close()


def test_a_missing_browser_skips_with_the_reason_and_fails_under_make_test(monkeypatch):
    """``make test`` sets A4D_REQUIRE_BROWSER=1: a machine without Chromium must not pass silently."""
    import test_console_browser as me

    monkeypatch.setattr(me, "CHROMIUM", None)
    monkeypatch.delenv("A4D_REQUIRE_BROWSER", raising=False)
    with pytest.raises(pytest.skip.Exception, match="chromium not found.*apt-get install chromium chromium-driver"):
        me.require_browser()
    monkeypatch.setenv("A4D_REQUIRE_BROWSER", "1")
    with pytest.raises(pytest.fail.Exception, match="make test requires the browser test.*apt-get install"):
        me.require_browser()
    monkeypatch.setattr(me, "CHROMIUM", "/usr/bin/chromium")
    monkeypatch.setattr(me, "DRIVER", "/usr/bin/chromedriver")
    me.require_browser()  # both there: nothing to say
