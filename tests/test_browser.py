"""Headless Chromium opens a report and the index (issue: browser test).

A tiny report and an index are written into tmp_path (no dependence on reports/), then opened
from ``file://`` in Chromium driven over the DevTools protocol on ``--remote-debugging-pipe``
(stdlib only: JSON messages separated by NUL bytes on file descriptors 3 and 4). Checked: the
screenshot is not blank (many colours, the verdict banner's colour among them), the verdict is
in the rendered DOM, the page requested nothing but ``file://`` URLs, and nothing was logged as
an error. A control page proves the harness sees a request to another host and a console error.

Skipped, with the reason, where Chromium is not installed (Debian: ``apt-get install chromium``),
except in CI (``CI=true``, which .ci/run's runner sets), where a missing Chromium fails the test.
"""
from __future__ import annotations

import base64
import fcntl
import io
import json
import os
import queue
import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
IN_CI = os.environ.get("CI", "").lower() == "true"
pytestmark = pytest.mark.skipif(CHROMIUM is None and not IN_CI, reason="Chromium is not installed (/usr/bin/chromium "
                                                                       "missing; Debian: apt-get install chromium)")


def test_chromium_is_installed_where_ci_runs():
    """In CI the browser test is required: .ci/run installs Chromium, and its absence fails here."""
    assert CHROMIUM is not None, "Chromium is not installed: .ci/run must install it (apt-get install chromium)"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-extensions", "--disable-default-apps", "--mute-audio", "--hide-scrollbars",
         "--host-resolver-rules=MAP * ~NOTFOUND",  # nothing resolves: no request can leave this machine
         "--window-size=1200,900", "--remote-debugging-pipe"]
TIMEOUT = 30.0


class Browser:
    """A Chromium process and a DevTools session on one page target, over a pipe."""

    def __init__(self, profile: Path):
        to_child, self._to_browser = self._high_pipe()
        self._from_browser, from_child = self._high_pipe()

        def wire_descriptors():  # DevTools reads commands on fd 3 and writes replies on fd 4
            os.dup2(to_child, 3)
            os.dup2(from_child, 4)

        self.process = subprocess.Popen([CHROMIUM, *FLAGS, f"--user-data-dir={profile}", "about:blank"],
                                        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL, close_fds=False, preexec_fn=wire_descriptors)
        os.close(to_child)
        os.close(from_child)
        self._messages: queue.Queue = queue.Queue()
        self._pending: list[dict] = []
        self._next_id = 0
        threading.Thread(target=self._read, daemon=True).start()
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self.session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for domain in ("Page", "Network", "Runtime", "Log"):
            self.call(f"{domain}.enable", session=True)

    @staticmethod
    def _high_pipe() -> tuple[int, int]:
        """A pipe whose ends are >= 10 and close-on-exec (so dup2 onto 3 and 4 never clobbers them)."""
        ends = []
        for fd in os.pipe():
            ends.append(fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10))
            os.close(fd)
        return ends[0], ends[1]

    def _read(self) -> None:
        buffer = b""
        while True:
            try:
                chunk = os.read(self._from_browser, 1 << 16)
            except OSError:
                chunk = b""
            if not chunk:
                self._messages.put(None)
                return
            buffer += chunk
            while b"\0" in buffer:
                message, buffer = buffer.split(b"\0", 1)
                self._messages.put(json.loads(message))

    def _next(self, deadline: float) -> dict:
        message = self._messages.get(timeout=max(0.01, deadline - time.monotonic()))
        if message is None:
            raise RuntimeError("Chromium closed the DevTools pipe")
        return message

    def call(self, method: str, params: dict | None = None, session: bool = False) -> dict:
        self._next_id += 1
        command = {"id": self._next_id, "method": method, "params": params or {}}
        if session:
            command["sessionId"] = self.session
        os.write(self._to_browser, json.dumps(command).encode() + b"\0")
        deadline = time.monotonic() + TIMEOUT
        while True:
            message = self._next(deadline)
            if message.get("id") == self._next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})
            self._pending.append(message)

    def events(self) -> list[dict]:
        """Every event received so far (the list is emptied)."""
        while True:
            try:
                message = self._messages.get_nowait()
            except queue.Empty:
                break
            if message is not None:
                self._pending.append(message)
        events, self._pending = [m for m in self._pending if "method" in m], []
        return events

    def open(self, url: str, settle: float = 0.5) -> dict:
        """Navigate, wait for the load event, and return what the page did.

        Returns ``{"requests": [urls], "errors": [messages], "text": innerText, "png": bytes}``.
        """
        self.events()
        result = self.call("Page.navigate", {"url": url}, session=True)
        assert not result.get("errorText"), result
        deadline = time.monotonic() + TIMEOUT
        seen: list[dict] = []
        while not any(e["method"] == "Page.loadEventFired" for e in seen):
            seen.append(self._next(deadline))
        time.sleep(settle)
        text = self.call("Runtime.evaluate", {"expression": "document.body.innerText", "returnByValue": True},
                         session=True)["result"]["value"]
        png = base64.b64decode(self.call("Page.captureScreenshot", {"format": "png"}, session=True)["data"])
        events = [e for e in seen + self.events() if e.get("sessionId", self.session) == self.session]
        requests = [e["params"]["request"]["url"] for e in events if e["method"] == "Network.requestWillBeSent"]
        errors = [json.dumps(e["params"])[:300] for e in events
                  if (e["method"] == "Runtime.consoleAPICalled" and e["params"].get("type") in ("error", "assert"))
                  or e["method"] == "Runtime.exceptionThrown"
                  or (e["method"] == "Log.entryAdded" and e["params"]["entry"].get("level") == "error")
                  or e["method"] == "Network.loadingFailed"]
        return {"requests": requests, "errors": errors, "text": text, "png": png}

    def close(self) -> None:
        try:
            self.call("Browser.close")
        except Exception:
            pass
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        for fd in (self._to_browser, self._from_browser):
            try:
                os.close(fd)
            except OSError:
                pass


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    chromium = Browser(tmp_path_factory.mktemp("chromium-profile"))
    yield chromium
    chromium.close()


def tiny_certificate(system, model):
    """A certificate of ``model`` with a passed model check, a failed Theorem 2 and a passed grid."""
    from verify import checks as registry
    from verify.certificate import Certificate, Check, Term

    checks = {
        "model": Check("model", "pass", {"V_at_origin": Term(0.0, "exact", "float64 evaluation")},
                       "Theorem 1 preconditions hold", {"checks": {"V(0) = 0": "pass"}}),
        "theorem2": Check("theorem2", "fail", {
            "L_f": Term(4.5, "upper_bound", "interval Jacobian"), "e": Term(1.9, "exact", "max over the data"),
            "delta": Term(0.27, "upper_bound", "KD-tree"), "lhs": Term(2.0e3, "upper_bound", "lhs"),
            "rhs": Term(8.0e-4, "lower_bound", "rhs"), "ratio": Term(2.5e6, "upper_bound", "lhs / rhs"),
            "r": Term(0.13, "exact", "radius"), "r_star": Term(None, "estimate", "none")},
            "Theorem 2's condition is not established", {
                "radii": [{"r": 0.1, "lhs": 2.0e3, "rhs": 5e-4, "holds": False},
                          {"r": 0.13, "lhs": 2.0e3, "rhs": 8e-4, "holds": False}]}),
        "grid": Check("grid", "pass", {"level": Term(0.3, "lower_bound", "interval jets"),
                                       "excluded_radius": Term(0.026, "exact", "0.02 x half-width"),
                                       "certified_area_fraction": Term(0.2, "estimate", "grid")},
                      "every true trajectory starting in {V <= 0.3} stays in it",
                      {"cells": {"fail": 1, "unknown": 1}, "failing_cells": [[0.8, 0.8, 1.1, 1.1]],
                       "unknown_cells": [[-1.1, -1.1, -0.8, -0.8]]}),
    }
    certificate = Certificate.create(system=system, model={"path": "m.pt", "sha256": "0" * 64, "config": {}},
                                     dataset={"n": 1}, checks=checks, required=list(checks), settings={},
                                     versions={}, timings={}, claim_of=registry.claim_of)
    return Certificate.from_json(json.loads(certificate.dumps()), claim_of=registry.claim_of)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """A tiny report (hand-made fail certificate, figures of an untrained model) and an index."""
    import torch

    import coils
    from verify.report import _html as report

    torch.manual_seed(0)
    model = coils.CoILSModel(coils.get_system("vanderpol"),
                             coils.ModelConfig(hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8)))
    folder = tmp_path_factory.mktemp("site")
    (folder / "vanderpol").mkdir()
    certificate = tiny_certificate(model.system, model)
    report.write_report(folder / "vanderpol" / "report.html", certificate, model, grid=41, basin_grid=9,
                        basin_t_final=1.0, trajectories=2, trajectory_t_final=1.0, loss_history=[1.0, 0.4])
    (folder / "vanderpol" / "certificate.json").write_text(certificate.dumps())
    entries = [{"name": "vanderpol", "certificate": certificate, "report": "vanderpol/report.html",
                "certificate_file": "vanderpol/certificate.json"}]
    (folder / "index.html").write_text(report.render_index(entries))
    control = folder / "control.html"
    control.write_text('<!DOCTYPE html><html><body><p>control</p><img src="http://example.invalid/x.png">'
                       '<script>console.error("deliberate error")</script></body></html>')
    return folder


def colours(png: bytes) -> dict:
    from PIL import Image

    image = Image.open(io.BytesIO(png)).convert("RGB")
    counts = image.getcolors(maxcolors=1 << 24)
    return {colour: count for count, colour in counts}


def assert_clean(page: dict) -> None:
    foreign = [url for url in page["requests"] if not url.startswith("file://")]
    assert not foreign, f"the page requested other places: {foreign}"
    assert not page["errors"], f"the page logged errors: {page['errors']}"


def assert_not_blank(page: dict, banner_rgb: tuple[int, int, int], shot: Path) -> None:
    shot.write_bytes(page["png"])
    found = colours(page["png"])
    total = sum(found.values())
    assert len(found) >= 16, f"screenshot {shot} has only {len(found)} colours"
    assert max(found.values()) / total < 0.97, f"screenshot {shot} is almost uniform"
    assert banner_rgb in found, f"the verdict banner colour {banner_rgb} is not in {shot}"


def test_harness_sees_requests_and_errors(browser, site):
    page = browser.open((site / "control.html").as_uri())
    assert "control" in page["text"]
    assert any(url.startswith("http://example.invalid") for url in page["requests"]), page["requests"]
    assert any("deliberate error" in error for error in page["errors"]), page["errors"]


def test_report_renders_offline(browser, site, tmp_path):
    page = browser.open((site / "vanderpol" / "report.html").as_uri())
    assert "Verdict: FAIL" in page["text"] and "What is proven" in page["text"]
    assert "What is not proven" in page["text"] and "times the computed RHS" in page["text"]
    assert_clean(page)
    assert_not_blank(page, (255, 235, 233), tmp_path / "report.png")  # the fail banner's background


def test_index_renders_offline_and_links_the_report(browser, site, tmp_path):
    page = browser.open((site / "index.html").as_uri())
    assert "vanderpol" in page["text"] and "FAIL" in page["text"]
    assert_clean(page)
    assert_not_blank(page, (207, 34, 46), tmp_path / "index.png")  # the FAIL chip
    link = browser.call("Runtime.evaluate", {"expression": "document.querySelector('a[href$=\"report.html\"]').href",
                                             "returnByValue": True}, session=True)["result"]["value"]
    assert link == (site / "vanderpol" / "report.html").as_uri()
    followed = browser.open(link)
    assert "Verdict: FAIL" in followed["text"]
    assert_clean(followed)
