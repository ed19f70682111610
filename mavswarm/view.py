"""The live view: a web page of the formation while it flies (``fly``/``demo --view [HOST:]PORT``).

:class:`LiveView` is a :class:`mavswarm.taps.Tap`. On the bridge's thread it
only appends tick records (kept at ``keep_hz``, a bounded ring) and events to
deques, and snapshots one link's counters every few ticks. An aiohttp server
on its own thread and event loop serves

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
import threading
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
        How much of the run the page can show (older records leave the ring).
    """

    def __init__(self, host: str, port: int, meta: dict, links: Any = None, keep_hz: float = 10.0,
                 history_s: float = 600.0):
        self.meta = meta
        self._lines = list(getattr(links, "lines", {}).items())  # [((src, dst), DelayLine)]
        self._names = list(getattr(links, "ids", []))
        self._keep_dt = 1.0 / keep_hz
        self._last_kept = -math.inf
        self._ring: collections.deque = collections.deque(maxlen=int(keep_hz * history_s))
        self._seq = 0
        self._events: collections.deque = collections.deque(maxlen=500)
        self._link_snap: dict[str, dict] = {}
        self._tick_n = 0
        self._next_link = 0
        self._lemma_cache: dict[tuple, Any] = {}
        self.requests = 0
        self._loop = asyncio.new_event_loop()
        self._runner = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._serve, args=(host, port), name="mavswarm-view", daemon=True)
        self._thread.start()
        if not self._ready.wait(10.0):
            raise OSError(f"live view on {host}:{port} did not start")
        if self._error is not None:
            err = self._error
            raise OSError(f"live view on {host}:{port}: {getattr(err, 'strerror', None) or err}")

    # ------------------------------------------------------------ the Tap (bridge thread: never blocks)
    def on_tick(self, r: TickRecord) -> None:
        self._tick_n += 1
        if self._lines and self._tick_n % 5 == 0:  # one link's counters every 5th tick
            (s, d), line = self._lines[self._next_link]
            self._next_link = (self._next_link + 1) % len(self._lines)
            st = line.stats
            self._link_snap[f"{self._names[s]}->{self._names[d]}"] = st.summary(model=False) | {"_line": (s, d)}
        if r.t_s - self._last_kept < self._keep_dt:
            return
        self._last_kept = r.t_s
        self._seq += 1
        self._ring.append((self._seq, r))

    def on_event(self, t_s: float, text: str) -> None:
        self._events.append((t_s, text))

    def on_packet(self, k: int, raw: bytes) -> None:
        pass

    # ------------------------------------------------------------ the server's thread
    def state(self, since: int) -> dict:
        """What ``/api/state?since=N`` answers (also for tests)."""
        recs = [(q, r) for q, r in list(self._ring) if q > since][-MAX_BATCH:]
        ticks = {
            "seq": [q for q, _ in recs], "t": [r.t_s for _, r in recs], "phase": [r.phase for _, r in recs],
            "t_engage_s": recs[-1][1].t_engage_s if recs else None,
            "pos": [r.pos_m for _, r in recs],
            "err": [[a + b for a, b in zip(r.spacing_error_m, r.velocity_error_m_s)] for _, r in recs],
            "delay": [r.delay_s for _, r in recs],
            "min_sep": [r.min_separation_m for _, r in recs],
        }
        links = {}
        for name, s in sorted(list(self._link_snap.items())):
            h = headline(s)
            h["lemma1"] = self._lemma(s)
            links[name] = h
        return {"live": True, "meta": self.meta, "seq": recs[-1][0] if recs else since, "ticks": ticks,
                "events": list(self._events), "links": links, "summary": None}

    def _lemma(self, s: dict) -> dict | None:
        d = s.get("mean_distance_m")
        if not d or not math.isfinite(d):
            return None
        key = (s["_line"], round(d, 1))
        if key not in self._lemma_cache:
            line = dict(self._lines)[s["_line"]]
            self._lemma_cache[key] = line.stats.lemma1(round(d, 1))
        return self._lemma_cache[key]

    def _serve(self, host: str, port: int) -> None:
        from aiohttp import web

        asyncio.set_event_loop(self._loop)
        page = page_html(self.meta.get("title", "mavswarm"))
        js = plotly_js()

        async def index(_request):
            return web.Response(text=page, content_type="text/html")

        async def plotly(_request):
            return web.Response(text=js, content_type="application/javascript",
                                headers={"Cache-Control": "max-age=3600"})

        async def api_state(request):
            self.requests += 1
            try:
                since = int(request.query.get("since", "0"))
            except ValueError:
                since = 0
            body = json.dumps(_finite(self.state(since)), separators=(",", ":"))
            return web.Response(text=body, content_type="application/json", headers={"Cache-Control": "no-store"})

        app = web.Application()
        app.add_routes([web.get("/", index), web.get("/plotly.min.js", plotly), web.get("/api/state", api_state)])

        async def start():
            self._runner = web.AppRunner(app, access_log=None, handle_signals=False)
            await self._runner.setup()
            site = web.TCPSite(self._runner, host, port, reuse_address=True)
            await site.start()
            sock = site._server.sockets[0]  # the bound port (port 0 picks one)
            self.host, self.port = sock.getsockname()[:2]

        try:
            self._loop.run_until_complete(start())
        except BaseException as exc:  # noqa: BLE001 - reported to the constructor
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        self._loop.run_forever()
        self._loop.run_until_complete(self._runner.cleanup())
        self._loop.close()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def close(self) -> None:
        """Stop serving (the page then says so)."""
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=5.0)

    def __enter__(self) -> "LiveView":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
