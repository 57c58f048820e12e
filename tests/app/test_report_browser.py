"""`companion report`'s HTML in a real browser: Debian's headless Chromium loads it with the network blocked, logs
nothing to its console, and every figure decodes; a screenshot is kept in runs/test-artifacts/."""

from __future__ import annotations

import html
import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from companion.reporting import write_report
from sitl.fly import FlyOptions, fly

SCENARIO = Path(__file__).resolve().parents[1] / "fixtures" / "scenario_ci.toml"
ARTIFACTS = Path(__file__).resolve().parents[2] / "runs" / "test-artifacts"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(CHROMIUM is None, reason="no headless Chromium: `apt-get update && apt-get install -y chromium` "
                                                "(Debian) to run the browser test"),
]

#: Appended to a copy of the page: after the load event, how many images there are and how many decoded.
_CHECK = """<script>
window.addEventListener('load', () => {
  const imgs = [...document.images];
  document.body.setAttribute('data-check', JSON.stringify({
    alts: imgs.map(i => i.alt), decoded: imgs.filter(i => i.complete && i.naturalWidth > 0).map(i => i.alt)}));
});
</script>"""


def _chromium(*args: str) -> subprocess.CompletedProcess[str]:
    assert CHROMIUM is not None
    # --proxy-server to a closed port: the page must load with no network at all
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--proxy-server=127.0.0.1:9",
           "--enable-logging=stderr", "--v=0", "--virtual-time-budget=10000", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fly_browser")
    fly(FlyOptions(scenario=str(SCENARIO), out_dir=out, offline=True, perception="oracle", duration_s=5.0,
                   plot=False))
    write_report(out / "session.mcap", out / "report")
    return out / "report"


def test_report_loads_offline_with_every_figure_and_a_quiet_console(report_dir: Path):
    page = report_dir / "report.html"
    text = page.read_text(encoding="utf-8")
    refs = re.findall(r"""(?:src|href)=['"]([^'"]+)""", text)
    assert refs and all(r.startswith("data:") for r in refs), [r[:40] for r in refs if not r.startswith("data:")]
    figures = json.loads((report_dir / "summary.json").read_text())["figures"]
    assert set(figures) >= {"path3d", "error", "health", "latency", "detections"}
    probe = report_dir / "probe.html"
    probe.write_text(text.replace("</body>", _CHECK + "\n</body>"), encoding="utf-8")
    r = _chromium("--dump-dom", probe.as_uri())
    assert r.returncode == 0, r.stderr[-2000:]
    m = re.search(r'data-check="([^"]*)"', r.stdout)
    assert m, "the load event never fired"
    check = json.loads(html.unescape(m.group(1)))
    assert check["alts"] == list(figures)  # every figure, in the summary's order
    assert check["decoded"] == check["alts"]
    console = [ln for ln in r.stderr.splitlines() if "CONSOLE" in ln or "Uncaught" in ln]
    assert console == []
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shot = ARTIFACTS / "report_chromium.png"
    shot.unlink(missing_ok=True)
    r = _chromium(f"--screenshot={shot}", "--window-size=1200,3200", "--hide-scrollbars", page.as_uri())
    assert r.returncode == 0 and shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
