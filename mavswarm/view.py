"""The live view: a web page of the formation while it flies (``fly``/``demo --view [HOST:]PORT``).

:class:`LiveView` is a :class:`mavswarm.taps.Tap`. On the bridge's thread it
appends ``keep_hz`` records a second and every event to a bounded deque (no
system call; when full the oldest go, counted in :attr:`LiveView.dropped`); a
helper thread (:class:`mavswarm.feeder.Feeder`) writes them every 10 ms, as
short lines of JSON with each link's counters once a second, to the server. The server is another process (``python -m mavswarm.view``:
its JSON encoding and its clients never compete with the control loop for
the interpreter; it runs at nice +10), aiohttp on an event loop, serving

* ``/`` — the page (``mavswarm/static/view.html`` + ``view.js``), which
  polls ``/api/state`` every 100 ms (10 Hz) and redraws with plotly.js;
* ``/plotly.min.js`` — plotly.js as the ``plotly`` Python package ships it
  (nothing is fetched from the internet; the page works offline);
* ``/api/state?since=N`` — JSON: the run's metadata, the records after
  sequence number ``N`` (at most ``MAX_BATCH``), the events, each link's
  headline statistics (:func:`mavswarm.linkstats.headline`) with Lemma 1 at its
  mean distance.

The page asks; the server answers with what it has. A slow or vanished
browser asks less often or not at all: it loses updates, the bridge never
waits for it. The panels are the report's (:mod:`mavswarm.report` renders the
same page from a run's records, without a server).
"""

from __future__ import annotations

import asyncio
import collections
import json
import math
import os
import pickle
import sys
import threading
import time
from importlib import resources
from typing import Any, Sequence

from .linkstats import headline
from .taps import TickRecord

__all__ = ["LiveView", "parse_view_address", "page_html", "plotly_js", "meta_of"]

MAX_BATCH = 2000


def parse_view_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` → (host, port); host 127.0.0.1 by default. ValueError with a one-line reason."""
    host, sep, port = str(text).strip().rpartition(":")
    host = host.strip("[]") if sep else "127.0.0.1"
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"--view expects [HOST:]PORT, got {text!r}") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"--view port must be in 0..65535, got {p}")
    return host or "127.0.0.1", p


def _static(name: str) -> str:
    return (resources.files("mavswarm") / "static" / name).read_text(encoding="utf-8")


def plotly_js() -> str:
    """plotly.js as installed with the ``plotly`` package."""
    from plotly.offline import get_plotlyjs

    return get_plotlyjs()


def page_html(title: str, data: dict | None = None, inline_plotly: bool = False) -> str:
    """The page: live (``data`` None: it polls ``/api/state``) or static with ``data`` embedded (the report)."""
    html = _static("view.html")
    script = ("<script>" + plotly_js() + "</script>") if inline_plotly else '<script src="/plotly.min.js"></script>'
    payload = "null" if data is None else json.dumps(_finite(data), separators=(",", ":")).replace("</", "<\\/")
    return (html.replace("{{TITLE}}", _esc(title)).replace("{{PLOTLY}}", script)
            .replace("{{DATA}}", payload).replace("{{VIEWJS}}", _static("view.js")))


def _esc(s: str) -> str:
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def _finite(x: Any) -> Any:
    """NaN and inf as None (JSON has neither)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def meta_of(names: Sequence[str], follower_ids: Sequence[int], offsets_m: Sequence[Sequence[float]],
            tau_max_s: float | None, title: str) -> dict:
    """What the page needs besides the records: vehicle names, slots relative to the leader (−offset), τ."""
    return {"names": list(names), "follower_ids": list(follower_ids),
            "slots_m": [[-float(o[0]), -float(o[1])] for o in offsets_m],
            "tau_max_s": tau_max_s, "title": title}


class LiveView:
    """Serve the live view of a run on ``host:port`` (port 0: any free port; see :attr:`url`).

    Parameters
    ----------
    host, port : str, int
    meta : dict
        :func:`meta_of`.
    links : NeighbourLinks, optional
        The bridge's links (a :class:`mavswarm.bridge.DelayedLinks` has per-link statistics).
    keep_hz : float
        Records kept per second of the run (the page's resolution).
    history_s : float
        How much of the run the page can show (older records leave the server's ring).

    Raises
    ------
    OSError
        The server could not bind (the message says why) or did not start.
    """

    def __init__(self, host: str, port: int, meta: dict, links: Any = None, keep_hz: float = 10.0,
                 history_s: float = 600.0, queue_len: int = 2048):
        from .feeder import Feeder, StartError

        self.meta = meta
        self._lines = list(getattr(links, "lines", {}).items())  # [((src, dst), DelayLine)]
        names = list(getattr(links, "ids", []))
        self._link_names = [f"{names[s]}->{names[d]}" for (s, d), _ in self._lines]
        self._keep_dt = 1.0 / keep_hz
        self._last_kept = -math.inf
        self._next_links = 0.0
        lemma = {}
        for name, (_, line) in zip(self._link_names, self._lines):
            m = getattr(line.stats, "model", None)
            if getattr(m, "params", None) is not None and getattr(m, "density_per_m2", None) is not None:
                lemma[name] = (m.density_per_m2, m.params, line.stats.tau_max_s)
        init = pickle.dumps({"meta": meta, "lemma": lemma, "ring": int(keep_hz * history_s)})
        try:
            self._feed = Feeder(["mavswarm.view", host, str(port)], len(init).to_bytes(8, "big") + init,
                                self._encode, maxlen=queue_len)
        except StartError as exc:
            raise OSError(f"live view on {host}:{port}: {exc}") from None
        _, self.host, p = self._feed.ready_line.split()
        self.port = int(p)

    @property
    def dropped(self) -> int:
        """Records and events the server was too slow to take."""
        return self._feed.dropped

    @property
    def sent(self) -> int:
        return self._feed.written

    # ------------------------------------------------------------ the Tap (bridge thread: never blocks)
    def on_tick(self, r: TickRecord) -> None:
        if r.t_s - self._last_kept < self._keep_dt:
            return
        self._last_kept = r.t_s
        self._feed.put(r)

    def on_event(self, t_s: float, text: str) -> None:
        self._feed.put(("E", t_s, text))

    def on_packet(self, k: int, raw: bytes) -> None:
        pass

    # ------------------------------------------------------------ the feeder's thread
    def _encode(self, items: list) -> bytes:
        out = []
        for it in items:
            if isinstance(it, TickRecord):
                out.append(["T", it.t_s, it.phase, it.t_engage_s if math.isfinite(it.t_engage_s) else None, it.pos_m,
                            [a + b for a, b in zip(it.spacing_error_m, it.velocity_error_m_s)], it.delay_s,
                            it.min_separation_m])
            else:
                out.append(list(it))
        now = time.monotonic()
        if self._lines and now >= self._next_links:  # each link's counters once a second (read, never written here)
            self._next_links = now + 1.0
            for name, (_, line) in zip(self._link_names, self._lines):
                s = line.stats.summary(model=False)
                s["histogram"] = [[b["lo_s"], b["hi_s"], b["count"]] for b in s["histogram"]["bins"]]
                out.append(["L", name, _finite(s)])
        return "".join(json.dumps(o, separators=(",", ":")) + "\n" for o in out).encode()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    @property
    def pid(self) -> int:
        return self._feed.pid

    @property
    def _proc(self):
        return self._feed.proc

    def close(self) -> None:
        """Stop serving: what is queued is sent, end of input, the server exits (killed after 5 s)."""
        self._feed.close()

    def __enter__(self) -> "LiveView":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# --------------------------------------------------------------------------- #
# The server process
# --------------------------------------------------------------------------- #


class _State:
    """What the server knows: a ring of records, the events, each link's latest counters."""

    def __init__(self, meta: dict, lemma: dict, ring: int):
        self.meta = meta
        self.lemma_inputs = lemma
        self.ring: collections.deque = collections.deque(maxlen=ring)
        self.seq = 0
        self.events: collections.deque = collections.deque(maxlen=500)
        self.links: dict[str, dict] = {}
        self._lemma_cache: dict[tuple, Any] = {}

    def feed(self, line: bytes) -> None:
        try:
            msg = json.loads(line)
        except ValueError:
            return
        if msg[0] == "T":
            self.seq += 1
            self.ring.append((self.seq, msg[1:]))
        elif msg[0] == "E":
            self.events.append((msg[1], msg[2]))
        elif msg[0] == "L":
            s = msg[2]
            s["histogram"] = {"bins": [{"lo_s": lo, "hi_s": math.inf if hi is None else hi, "count": c}
                                       for lo, hi, c in s["histogram"]]}
            self.links[msg[1]] = s

    def lemma1(self, name: str, s: dict) -> dict | None:
        d = s.get("mean_distance_m")
        if name not in self.lemma_inputs or not d or not math.isfinite(d):
            return None
        key = (name, round(d, 1))
        if key not in self._lemma_cache:
            from .reliability import reliability_approx, reliability_exact

            lam, params, tau = self.lemma_inputs[name]
            dd = round(d, 1)
            self._lemma_cache[key] = {"distance_m": dd, "approx": float(reliability_approx(dd, lam, tau, params)),
                                      "exact": float(reliability_exact(dd, lam, tau, params))}
        return self._lemma_cache[key]

    def state(self, since: int) -> dict:
        """What ``/api/state?since=N`` answers."""
        recs = [(q, r) for q, r in list(self.ring) if q > since][-MAX_BATCH:]
        ticks = {"seq": [q for q, _ in recs], "t": [r[0] for _, r in recs], "phase": [r[1] for _, r in recs],
                 "t_engage_s": recs[-1][1][2] if recs else None, "pos": [r[3] for _, r in recs],
                 "err": [r[4] for _, r in recs], "delay": [r[5] for _, r in recs],
                 "min_sep": [r[6] for _, r in recs]}
        links = {}
        for name, s in sorted(self.links.items()):
            h = headline(s)
            h["lemma1"] = self.lemma1(name, s)
            links[name] = h
        return {"live": True, "meta": self.meta, "seq": recs[-1][0] if recs else since, "ticks": ticks,
                "events": list(self.events), "links": links, "summary": None}


def _serve(host: str, port: int) -> int:
    """The server process: init from stdin (length-prefixed pickle), then records as JSON lines until EOF."""
    from aiohttp import web

    try:
        os.nice(10)  # the control loop first: on a busy machine the scheduler lets the view wait, not the bridge
    except OSError:
        pass
    stdin = sys.stdin.buffer
    n = int.from_bytes(stdin.read(8), "big")
    init = pickle.loads(stdin.read(n))
    st = _State(init["meta"], init["lemma"], init["ring"])
    loop = asyncio.new_event_loop()
    asyncio.set_event_loop(loop)
    page = page_html(st.meta.get("title", "mavswarm"))
    js = plotly_js()

    async def index(_request):
        return web.Response(text=page, content_type="text/html")

    async def plotly(_request):
        return web.Response(text=js, content_type="application/javascript", headers={"Cache-Control": "max-age=3600"})

    async def api_state(request):
        try:
            since = int(request.query.get("since", "0"))
        except ValueError:
            since = 0
        body = json.dumps(_finite(st.state(since)), separators=(",", ":"))
        return web.Response(text=body, content_type="application/json", headers={"Cache-Control": "no-store"})

    app = web.Application()
    app.add_routes([web.get("/", index), web.get("/plotly.min.js", plotly), web.get("/api/state", api_state)])
    runner = web.AppRunner(app, access_log=None, handle_signals=False)
    loop.run_until_complete(runner.setup())
    site = web.TCPSite(runner, host, port)
    try:
        loop.run_until_complete(site.start())
    except OSError as exc:
        print(f"ERROR cannot listen on {host}:{port}: {exc.strerror or exc}", flush=True)
        return 2
    h, p = site._server.sockets[0].getsockname()[:2]
    print(f"READY {h} {p}", flush=True)

    def pump() -> None:  # the bridge's lines; at EOF (the run is over, or the bridge is gone) stop
        for line in stdin:
            loop.call_soon_threadsafe(st.feed, line)
        loop.call_soon_threadsafe(loop.stop)

    threading.Thread(target=pump, daemon=True).start()
    loop.run_forever()
    loop.run_until_complete(runner.cleanup())
    return 0


if __name__ == "__main__":  # pragma: no cover - the server process of LiveView
    sys.exit(_serve(sys.argv[1], int(sys.argv[2])))
