"""report.html in a real headless Chromium: every image loads, the MAE table is there, nothing is fetched.

Skipped only when Chromium is absent (``.ci/run`` installs Debian's ``chromium``).
The page is opened from disk, in a browser with networking off, through a
copy that adds one script: after the load event it writes what the DOM holds
(images and their natural widths, the table) into the page, which
``--dump-dom`` then prints.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest
from test_report_helpers import tracking_results, write_compare_folder
from typer.testing import CliRunner

from piezoctl.cli import app

CHROMIUM = next((p for p in (os.environ.get("CHROMIUM"), shutil.which("chromium"), shutil.which("chromium-browser"),
                             "/usr/bin/chromium") if p and Path(p).is_file()), None)
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed (apt-get install chromium)")

PROBE = """
<script>
window.addEventListener('load', function () {
  var imgs = Array.from(document.images);
  var table = document.getElementById('mae-table');
  var res = {n: imgs.length,
             broken: imgs.filter(function (i) { return !(i.complete && i.naturalWidth > 0); })
                         .map(function (i) { return i.alt; }),
             widths: imgs.map(function (i) { return i.naturalWidth; }),
             table_rows: table ? table.querySelectorAll('tr').length - 1 : -1,
             resources: performance.getEntriesByType('resource').map(function (r) { return r.name; })};
  var pre = document.createElement('pre'); pre.id = 'probe-result'; pre.textContent = JSON.stringify(res);
  document.body.appendChild(pre);
});
</script>
"""


def render(page: Path) -> dict:
    """Load ``page`` (with the probe) in headless Chromium and return the probe's findings."""
    probe = page.with_name(".probe-" + page.name)
    probe.write_text(page.read_text(encoding="utf-8").replace("</body>", PROBE + "</body>"), encoding="utf-8")
    with tempfile.TemporaryDirectory(prefix="chromium-profile-") as profile:
        cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               "--disable-dev-shm-usage", f"--user-data-dir={profile}", "--virtual-time-budget=10000",
               "--dump-dom", probe.as_uri()]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    probe.unlink()
    m = re.search(r'<pre id="probe-result">(.*?)</pre>', r.stdout, re.S)
    assert m, f"chromium printed no probe result (rc {r.returncode}): {r.stderr[-2000:]}"
    return json.loads(m.group(1).replace("&quot;", '"').replace("&amp;", "&"))


@pytest.fixture(scope="module")
def compare_page(tmp_path_factory, paper_cfg, paper_cal):
    res = tracking_results(paper_cfg, paper_cal.hysteresis, ("emk", "observer", "proposed"), (10.0, 50.0), 0.8)
    d = write_compare_folder(tmp_path_factory.mktemp("cmpb") / "run", paper_cfg, paper_cal, res)
    r = CliRunner().invoke(app, ["report", str(d)])
    assert r.exit_code == 0, r.output
    return d / "report.html"


def test_every_image_loads_and_the_table_is_there(compare_page):
    found = render(compare_page)
    n_files = len(list((compare_page.parent / "figures").glob("*.png")))
    assert found["n"] == n_files == 13
    assert found["broken"] == [] and min(found["widths"]) > 300
    assert found["table_rows"] == 7  # 6 runs and the diverged one
    assert not [u for u in found["resources"] if not u.startswith("data:")]  # nothing fetched


def test_page_opens_without_its_folder(compare_page, tmp_path):
    """Self-contained: the page alone, copied elsewhere, still shows every figure."""
    alone = tmp_path / "report.html"
    shutil.copy(compare_page, alone)
    found = render(alone)
    assert found["n"] == 13 and found["broken"] == []


def test_probe_sees_a_broken_image(tmp_path):
    """The check itself: a page with a bad image is caught."""
    page = tmp_path / "bad.html"
    page.write_text("<!DOCTYPE html><html><body><img alt=good src='data:image/png;base64,"
                    "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mNk+M9QDwADhgGAWjR9awAAAABJRU5ErkJggg=='>"
                    "<img alt=bad src='data:image/png;base64,AAAA'>"
                    "<img alt=missing src='figures/none.png'></body></html>")
    found = render(page)
    assert found["n"] == 3 and sorted(found["broken"]) == ["bad", "missing"]
