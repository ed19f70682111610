"""How fast the live view updates in a real browser; prints JSON.

    python bench/view.py [--seconds S] [--speedup N] [--screenshot PATH]

Runs ``mavswarm demo --view 127.0.0.1:0`` (three mock vehicles, the delay shim,
the bridge over UDP), opens the page in headless Chromium (Debian's
``chromium``, driven by Playwright), and from the moment the formation engages
records when the page redrew (the page keeps the times of its last 50
redraws, ``window.mavswarmView.stamps``) for ``--seconds`` of wall time:
median and 90th-percentile interval between updates and the update rate
(target >= 5 Hz). Optionally saves a screenshot (the one in the README).
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0, help="wall seconds of formation to watch")
    ap.add_argument("--speedup", type=float, default=5.0)
    ap.add_argument("--screenshot", default=None, metavar="PATH")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    exe = shutil.which("chromium")
    if exe is None:
        sys.exit("bench/view.py: chromium is not installed (apt-get install -y chromium)")
    logs = tempfile.mkdtemp(prefix="mavswarm-bench-view-")
    duration = (args.seconds + 20.0) * args.speedup  # formation seconds: the window and a margin
    demo = subprocess.Popen([sys.executable, "-m", "mavswarm.cli", "demo", "--view", "127.0.0.1:0", "--speedup",
                             f"{args.speedup:g}", "--duration", f"{duration:g}", "--log-dir", logs],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
    try:
        url = None
        for line in demo.stdout:
            m = re.search(r"live view at (\S+)", line)
            if m:
                url = m.group(1)
                break
        if url is None:
            sys.exit("bench/view.py: the demo printed no live view address")
        with sync_playwright() as pw:
            b = pw.chromium.launch(executable_path=exe, args=FLAGS)
            page = b.new_page(viewport={"width": 1400, "height": 950})
            errors: list[str] = []
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.goto(url)
            page.wait_for_function("document.getElementById('phase').textContent === 'formation'", timeout=180_000)
            gaps: list[float] = []
            seen = page.evaluate("window.mavswarmView.updates")
            t_end = time.monotonic() + args.seconds
            while time.monotonic() < t_end:
                page.wait_for_timeout(1000)
                st = page.evaluate("[window.mavswarmView.updates, window.mavswarmView.stamps]")
                new = min(st[0] - seen, len(st[1]))
                seen = st[0]
                s = st[1][-new - 1:] if new else []
                gaps += [b_ - a_ for a_, b_ in zip(s, s[1:])]
            parts = page.evaluate("window.mavswarmView.parts")
            if args.screenshot:
                page.screenshot(path=args.screenshot, full_page=True)
            b.close()
        gaps.sort()
        n = len(gaps)
        out = {"updates": n + 1, "wall_s": args.seconds, "rate_hz": n / (sum(gaps) / 1e3) if n else 0.0,
               "interval_ms_median": gaps[n // 2] if n else None, "interval_ms_p90": gaps[int(0.9 * n)] if n else None,
               "last_redraw_ms": parts, "console_errors": errors, "target_rate_hz": 5.0}
        print(json.dumps(out, indent=2))
        return 0
    finally:
        demo.terminate()
        try:
            demo.wait(timeout=30)
        except subprocess.TimeoutExpired:
            demo.kill()
        shutil.rmtree(logs, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
