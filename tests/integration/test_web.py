"""The live page in a real headless browser (Debian's chromium, driven by Playwright): it loads,
the images update, the numbers are those of ``status`` for the cycle the page shows, and it
cannot command anything."""

from __future__ import annotations

import asyncio
import http.client
import shutil
import socket
import tempfile
import tomllib

import pytest

from niuts_daemon.config import parse_config
from niuts_daemon.service import Service
from tests.helpers.run import run_service
from tests.paths import DEFAULT_CONFIG

CHROMIUM = "/usr/bin/chromium"
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]

pytestmark = pytest.mark.skipif(
    shutil.which(CHROMIUM) is None, reason="Debian's chromium is not installed (.ci/run installs it)"
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cfg(port: int):
    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    d["web"] = {"enabled": True, "host": "127.0.0.1", "port": port}
    return parse_config(d)


def _request(port: int, method: str, path: str) -> tuple[int, bytes]:
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        c.request(method, path, body=b"{}" if method in ("POST", "PUT", "PATCH") else None)
        r = c.getresponse()
        return r.status, r.read()
    finally:
        c.close()


async def _wait_up(port: int) -> None:
    for _ in range(600):  # the page's process imports numpy and OpenCV first: slow on a loaded machine
        try:
            status, _ = await asyncio.to_thread(_request, port, "GET", "/snapshot.json")
            if status == 200:
                return
        except OSError:
            pass
        await asyncio.sleep(0.1)
    raise AssertionError("the live page's server did not come up")


@pytest.mark.timeout(180)
async def test_the_page_loads_updates_its_images_and_shows_the_numbers_of_status(tmp_path):
    from playwright.async_api import async_playwright

    port = _free_port()
    statuses: dict[int, dict] = {}
    svc: Service | None = None

    def keep(out) -> None:  # the status as `niuts ctl status` gives it, for each cycle
        statuses[out.seq] = svc.ops.status()

    svc = Service(_cfg(port), on_outcome=keep)
    seen: dict = {}

    async def during(s: Service) -> None:
        await _wait_up(port)
        async with async_playwright() as pw:
            browser = await pw.chromium.launch_persistent_context(  # a fresh profile: nothing carried over
                tempfile.mkdtemp(dir=tmp_path), executable_path=CHROMIUM, headless=True, args=FLAGS
            )
            try:
                page = browser.pages[0] if browser.pages else await browser.new_page()
                await page.goto(f"http://127.0.0.1:{port}/")
                await page.wait_for_function(
                    "() => [0, 1].every(i => document.getElementById('plane-' + i) && document.getElementById('plane-' + i).dataset.seq !== '')",
                    timeout=20000,
                )
                first = await page.evaluate(
                    "() => [0, 1].map(i => [document.getElementById('plane-' + i).dataset.seq, document.getElementById('plane-' + i).toDataURL()])"
                )
                await asyncio.sleep(1.0)
                later = await page.evaluate(
                    "() => [0, 1].map(i => [document.getElementById('plane-' + i).dataset.seq, document.getElementById('plane-' + i).toDataURL()])"
                )
                seen["images"] = (first, later)
                seen["shown"] = await page.evaluate(
                    """() => ({
                        seq: Number(document.body.dataset.seq),
                        mode: document.getElementById('mode').textContent,
                        power: document.getElementById('power').textContent,
                        error: document.getElementById('servo-error').textContent,
                        center: document.getElementById('corr-center').textContent,
                        lateral: document.getElementById('corr-lateral').textContent,
                        forms: document.querySelectorAll('form, button, input').length,
                    })"""
                )
                seen["size"] = await page.evaluate(
                    "() => [document.getElementById('plane-0').width, document.getElementById('plane-0').height]"
                )
            finally:
                await browser.close()
        for method in ("POST", "PUT", "DELETE", "PATCH"):  # read-only: nothing but GET and HEAD
            for path in ("/", "/snapshot.json", "/plane/0.png", "/arm", "/fire"):
                status, _ = await asyncio.to_thread(_request, port, method, path)
                seen.setdefault("refused", []).append(status)
        seen["mode_after"] = s.supervisor.mode.value
        s.stop_event.set()  # done: the run's duration is only a bound, for a loaded machine

    assert await run_service(svc, 90.0, during) == 0
    await asyncio.get_running_loop().shutdown_default_executor()
    first, later = seen["images"]
    assert seen["size"] == [400, 300]
    for (s0, url0), (s1, url1) in zip(first, later, strict=True):
        assert int(s1) > int(s0) and url0 != url1, "the planes' images did not update"
    shown = seen["shown"]
    st = statuses[shown["seq"]]  # the status of the very cycle the page shows
    assert shown["mode"] == st["mode"]
    want_power = (
        "UNKNOWN"
        if st["power"]["state"] == "unknown"
        else ("off" if st["power"]["state"] == "off" else f"ON {st['power']['level']:.2f}")
    )
    assert shown["power"] == want_power
    corr = {p["name"]: p["correlation"] for p in st["planes"]}
    for text, want in (
        (shown["error"], st["servo_error_mm"]),
        (shown["center"], corr["center"]),
        (shown["lateral"], corr["lateral"]),
    ):
        if want is None:
            assert text == "-"
        else:  # shown to 3 decimals
            assert text != "-" and abs(float(text) - want) <= 0.0006, (text, want)
    assert shown["forms"] == 0  # no control of any kind on the page
    assert set(seen["refused"]) == {405} and seen["mode_after"] == "DISARMED"
