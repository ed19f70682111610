"""Delay shim: one delay line per directed link j → i, driven by the reliability model.

A :class:`DelayLine` carries messages of any kind (a neighbour's state in the
bridge, raw MAVLink datagrams in the proxy, see :mod:`mavswarm.shim_proxy`).
The delay of each message is drawn when it is pushed, from a
:class:`DelayModel`:

* ``model`` (:class:`WirelessDelayModel`) — the paper's wireless model at the
  live distance: Nakagami-m fading on the desired link, path loss
  :math:`d^{-\\alpha}`, noise :math:`N_0W`, interference of a Poisson field of
  Rayleigh-faded interferers, and :math:`\\tau = S/(W\\log_2(1+\\mathrm{SINR}))`.
  Because noise and interference do not depend on the link length,
  :math:`\\mathrm{SINR}(d) = \\mathrm{SINR}(1\\,\\mathrm m)\\,d^{-\\alpha}`: the
  sampler draws :math:`\\mathrm{SINR}(1\\,\\mathrm m)` in batches with
  :func:`mavswarm.reliability.sample_sinr` and scales it by the live distance,
  which is exactly the model's distribution and costs about a microsecond per
  message. The fading and the interferer field are redrawn for every packet or
  once per coherence time.
* ``constant``, ``uniform`` (in :math:`(0, \\tau)`, the paper's Fig. 2
  validation) and ``trace`` (replay of a recorded ``t_s,delay_s[,link]`` CSV).

A deadline policy decides what happens to a late message (``deliver_late``,
``drop_late`` beyond :math:`\\tau_{\\max}`, ``drop_below_sinr_floor``), and
each line can preserve the order of its messages (a message is never
delivered after one pushed later) or not. Order is kept by dropping a message
that a newer one overtook (``overtaken="drop"``, the default: a state message
is superseded by the newer state, and one deep fade does not hold the newer
ones back) or by holding the newer ones behind it (``overtaken="hold"``: an
ordered link's head-of-line blocking). Time is injected: the
line reads time from the caller (``now_s``) or a clock object with
``.now()``; nothing here sleeps. Random draws come from a seeded
:class:`numpy.random.Generator`, so a run can be reproduced.

:class:`LinkStats` accumulates per-link statistics in constant memory: count,
delivered, dropped by reason, a delay histogram, the fraction within
:math:`\\tau_{\\max}` (the observed reliability, with its binomial standard
error) and, for the wireless model, Lemma 1 (approximate and exact) at the
mean distance for comparison.

Configuration: :func:`parse_shim_section` reads a ``shim:`` YAML section
through :class:`mavswarm.config.Node`; :func:`load_shim_model` reads a
standalone model file (a scenario plus a ``shim:`` section, a scenario alone,
or a ``shim:`` section alone over the embedded paper scenario).
"""

from __future__ import annotations

import csv
import heapq
import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .clock import Clock as _Clock
from .clock import VirtualClock as _VirtualClock
from .clock import WallClock as _WallClock
from .config import (SHIM_MODES, SHIM_OVERTAKEN, SHIM_POLICIES, ConfigError, Node, Scenario, ShimSection, load_scenario,
                     parse_yaml)
from .config import parse_shim_section as _parse_shim_section
from .reliability import LinkParams, reliability_approx, reliability_exact, sample_sinr

__all__ = [
    "Clock",
    "WallClock",
    "VirtualClock",
    "Draw",
    "DelayModel",
    "ConstantDelayModel",
    "UniformDelayModel",
    "TraceDelayModel",
    "WirelessDelayModel",
    "DelayTrace",
    "load_delay_trace",
    "make_delay_model",
    "POLICIES",
    "MODES",
    "OVERTAKEN",
    "DelayLine",
    "LinkStats",
    "ShimConfig",
    "parse_shim_section",
    "shim_config",
    "load_shim_model",
    "make_rng",
    "format_link_summary",
    "formation_delay_lines",
]

OVERTAKEN = SHIM_OVERTAKEN
MODES = SHIM_MODES  # the config module validates the section; the names stay here for the shim's users
POLICIES = SHIM_POLICIES
_LN2 = math.log(2.0)


# Clocks: the project's (see mavswarm.clock); re-exported for the proxy and the tests.
Clock = _Clock
WallClock = _WallClock
VirtualClock = _VirtualClock


def make_rng(seed: int | None, link: str | None = None) -> np.random.Generator:
    """A generator for one link: reproducible from ``seed`` and distinct per link name.

    ``seed=None`` gives fresh OS entropy.
    """
    if seed is None:
        return np.random.default_rng()
    key = [int(seed)] + ([zlib.crc32(link.encode("utf-8"))] if link else [])
    return np.random.default_rng(key)


# --------------------------------------------------------------------------- #
# Delay models
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class Draw:
    """One drawn delay: ``delay_s`` and the SINR behind it (``nan`` when the mode has none)."""

    delay_s: float
    sinr: float = math.nan


class DelayModel:
    """Base class: an immutable description of a delay distribution.

    Per-link state (random batches, coherence interval, trace cursor) lives in
    the sampler that :meth:`sampler` returns, so one model can drive many
    links.
    """

    mode: str = "?"
    has_sinr: bool = False

    def sampler(self, rng: np.random.Generator, link: str | None = None) -> "_Sampler":
        """A per-link sampler with ``draw(now_s, distance_m) -> Draw``."""
        raise NotImplementedError

    def describe(self) -> dict:
        """Parameters as a JSON-friendly dict."""
        return {"mode": self.mode}


class _Sampler:
    def draw(self, now_s: float, distance_m: float | None) -> Draw:  # pragma: no cover
        raise NotImplementedError


@dataclass(frozen=True)
class ConstantDelayModel(DelayModel):
    """Every message is delayed by ``delay_s``."""

    delay_s: float
    mode = "constant"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.delay_s) and self.delay_s >= 0):
            raise ValueError(f"constant delay_s must be finite and >= 0, got {self.delay_s}")

    def sampler(self, rng, link=None):
        """See :meth:`DelayModel.sampler`."""
        d = Draw(float(self.delay_s))

        class S(_Sampler):
            def draw(self, now_s, distance_m):
                return d

        return S()

    def describe(self) -> dict:
        """Parameters as a dict."""
        return {"mode": self.mode, "delay_s": self.delay_s}


@dataclass(frozen=True)
class UniformDelayModel(DelayModel):
    """Delays uniform in :math:`(0, \\tau)`, ``max_delay_s`` = τ (the paper's Fig. 2 validation)."""

    max_delay_s: float
    mode = "uniform"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_delay_s) and self.max_delay_s > 0):
            raise ValueError(f"uniform max_delay_s must be finite and > 0, got {self.max_delay_s}")

    def sampler(self, rng, link=None):
        """See :meth:`DelayModel.sampler`."""
        return _UniformSampler(rng, self.max_delay_s)

    def describe(self) -> dict:
        """Parameters as a dict."""
        return {"mode": self.mode, "uniform_max_s": self.max_delay_s}


class _UniformSampler(_Sampler):
    BATCH = 1024

    def __init__(self, rng, tau):
        self.rng, self.tau = rng, tau
        self.buf: list[float] = []

    def draw(self, now_s, distance_m):
        if not self.buf:
            # 1 - U is in (0, 1]; the open interval at 0 as in "uniform in (0, tau)"
            self.buf = (self.tau * (1.0 - self.rng.random(self.BATCH)))[::-1].tolist()
        return Draw(self.buf.pop())


@dataclass(frozen=True)
class DelayTrace:
    """A recorded delay trace: ``t_s`` (non-decreasing), ``delay_s``, optional ``link`` labels."""

    t_s: np.ndarray
    delay_s: np.ndarray
    link: tuple[str, ...] | None
    source: str = "<memory>"

    def for_link(self, link: str | None) -> tuple[np.ndarray, np.ndarray]:
        """Rows of one link (all rows if the trace has no ``link`` column)."""
        if self.link is None:
            return self.t_s, self.delay_s
        if link is None:
            raise ValueError(f"{self.source}: the trace has a link column; name the link")
        sel = np.array([x == link for x in self.link], bool)
        if not sel.any():
            raise ValueError(
                f"{self.source}: no rows for link {link!r} (links in the trace: "
                f"{', '.join(sorted(set(self.link)))})"
            )
        return self.t_s[sel], self.delay_s[sel]


def load_delay_trace(path: str | Path, source: str | None = None) -> DelayTrace:
    """Read a delay trace CSV with a header ``t_s,delay_s`` (optionally ``,link``).

    Raises
    ------
    ConfigError
        Missing file, bad header, or a malformed row (named by file and line):
        a non-numeric or non-finite value, a negative delay, or a time going
        backwards (within a link).
    """
    src = source or str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(src, "", "no such file (delay trace)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(src, "", f"cannot read the delay trace: {exc}") from None
    rows = list(csv.reader(text.splitlines()))
    while rows and not any(c.strip() for c in rows[0]):
        rows.pop(0)
    if not rows:
        raise ConfigError(src, "", "line 1: empty trace; expected a header t_s,delay_s[,link]")
    header = [c.strip() for c in rows[0]]
    if header not in (["t_s", "delay_s"], ["t_s", "delay_s", "link"]):
        raise ConfigError(src, "", f"line 1: expected the header t_s,delay_s or t_s,delay_s,link, found {','.join(header)!r}")
    has_link = len(header) == 3
    ts, ds, ls = [], [], []
    last_t: dict[str | None, float] = {}
    for lineno, row in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise ConfigError(src, "", f"line {lineno}: expected {len(header)} columns, found {len(row)}")
        try:
            t, d = float(row[0]), float(row[1])
        except ValueError:
            raise ConfigError(src, "", f"line {lineno}: expected two numbers, found {','.join(row)!r}") from None
        if not (math.isfinite(t) and math.isfinite(d)):
            raise ConfigError(src, "", f"line {lineno}: expected finite numbers, found {','.join(row)!r}")
        if d < 0:
            raise ConfigError(src, "", f"line {lineno}: expected delay_s >= 0, found {d:g}")
        lk = row[2].strip() if has_link else None
        if has_link and not lk:
            raise ConfigError(src, "", f"line {lineno}: empty link label")
        if lk in last_t and t < last_t[lk]:
            raise ConfigError(src, "", f"line {lineno}: t_s goes backwards ({t:g} after {last_t[lk]:g})")
        last_t[lk] = t
        ts.append(t)
        ds.append(d)
        ls.append(lk)
    if not ts:
        raise ConfigError(src, "", "no data rows after the header")
    return DelayTrace(np.array(ts), np.array(ds), tuple(ls) if has_link else None, src)


@dataclass(frozen=True)
class TraceDelayModel(DelayModel):
    """Replay a recorded trace.

    A message pushed at time ``t`` after the first message of its line gets
    the delay of the last trace row with ``t_s - t_s[0] <= t`` (step
    interpolation); beyond the end of the trace the last delay holds.
    """

    trace: DelayTrace
    mode = "trace"

    def sampler(self, rng, link=None):
        """See :meth:`DelayModel.sampler`; ``link`` selects rows when the trace has a link column."""
        t, d = self.trace.for_link(link)
        return _TraceSampler(t - t[0], d)

    def describe(self) -> dict:
        """Parameters as a dict."""
        return {"mode": self.mode, "trace_csv": self.trace.source, "rows": int(self.trace.t_s.size)}


class _TraceSampler(_Sampler):
    def __init__(self, t, d):
        self.t, self.d = t, d.tolist()
        self.t0: float | None = None
        self.i = 0

    def draw(self, now_s, distance_m):
        if self.t0 is None:
            self.t0 = now_s
        rel = now_s - self.t0
        # times are non-decreasing per call in normal use: advance a cursor
        i = self.i
        if i + 1 < len(self.t) and self.t[i + 1] <= rel or rel < self.t[i]:
            i = max(int(np.searchsorted(self.t, rel, side="right")) - 1, 0)
            self.i = i
        return Draw(self.d[i])


@dataclass(frozen=True)
class WirelessDelayModel(DelayModel):
    """The paper's wireless model (see the module docstring).

    Parameters
    ----------
    params : LinkParams
        Physical link parameters.
    density_per_m2 : float
        Interferer density λ (0: noise only).
    coherence_time_s : float or None
        ``None``: fading and interferer field redrawn for every packet
        (independent draws, as Lemma 1 assumes). Otherwise they are held for
        this long; the SINR then still follows the live distance.
    """

    params: LinkParams
    density_per_m2: float
    coherence_time_s: float | None = None
    mode = "model"
    has_sinr = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.density_per_m2) and self.density_per_m2 >= 0):
            raise ValueError(f"density_per_m2 must be finite and >= 0, got {self.density_per_m2}")
        if self.coherence_time_s is not None and not (
            math.isfinite(self.coherence_time_s) and self.coherence_time_s > 0
        ):
            raise ValueError(f"coherence_time_s must be > 0, got {self.coherence_time_s}")

    def sampler(self, rng, link=None):
        """See :meth:`DelayModel.sampler`."""
        return _WirelessSampler(self, rng)

    def delay_from_sinr_s(self, sinr: float) -> float:
        """τ = S / (W log2(1 + SINR)); ``inf`` for SINR = 0."""
        p = self.params
        c = math.log1p(sinr)
        return math.inf if c <= 0.0 else p.packet_size_bits * _LN2 / (p.bandwidth_hz * c)

    def describe(self) -> dict:
        """Parameters as a dict."""
        p = self.params
        return {
            "mode": self.mode,
            "density_per_m2": self.density_per_m2,
            "redraw": "per_packet" if self.coherence_time_s is None else "coherence_time",
            "coherence_time_s": self.coherence_time_s,
            "nakagami_m": p.nakagami_m,
            "path_loss_exponent": p.path_loss_exponent,
            "tx_power_w": p.tx_power_w,
            "noise_w_per_hz": p.noise_w_per_hz,
            "bandwidth_hz": p.bandwidth_hz,
            "packet_size_bits": p.packet_size_bits,
        }


class _WirelessSampler(_Sampler):
    # network draws in batches (each is a Poisson field: dozens of random numbers), growing from
    # FIRST_BATCH to BATCH so that a short-lived line (a Monte Carlo run) does not draw thousands it never uses
    FIRST_BATCH = 128
    BATCH = 4096

    def __init__(self, model: WirelessDelayModel, rng: np.random.Generator):
        self.model = model
        self.rng = rng
        self.alpha = model.params.path_loss_exponent
        self.buf: list[float] = []
        self.batch = self.FIRST_BATCH
        self.held: float | None = None
        self.held_until_s = -math.inf

    def _next_unit_sinr(self) -> float:
        if not self.buf:
            m = self.model
            self.buf = sample_sinr(self.rng, self.batch, 1.0, m.density_per_m2, m.params)[::-1].tolist()
            self.batch = min(2 * self.batch, self.BATCH)
        return self.buf.pop()

    def draw(self, now_s, distance_m):
        if distance_m is None or not (distance_m > 0 and math.isfinite(distance_m)):
            raise ValueError(f"the wireless model needs a distance > 0, got {distance_m}")
        ct = self.model.coherence_time_s
        if ct is None:
            s1 = self._next_unit_sinr()
        else:
            if self.held is None or now_s >= self.held_until_s:
                self.held = self._next_unit_sinr()
                # coherence intervals are aligned to multiples of ct
                self.held_until_s = (math.floor(now_s / ct) + 1.0) * ct
            s1 = self.held
        sinr = s1 * distance_m ** (-self.alpha)
        return Draw(self.model.delay_from_sinr_s(sinr), sinr)


def make_delay_model(
    mode: str,
    *,
    params: LinkParams | None = None,
    density_per_m2: float | None = None,
    coherence_time_s: float | None = None,
    constant_delay_s: float | None = None,
    uniform_max_s: float | None = None,
    trace: DelayTrace | str | Path | None = None,
) -> DelayModel:
    """Build a :class:`DelayModel` for ``mode`` in :data:`MODES`.

    Parameters
    ----------
    mode : {"model", "constant", "uniform", "trace"}
    params, density_per_m2, coherence_time_s
        For ``model``.
    constant_delay_s
        For ``constant``.
    uniform_max_s
        For ``uniform``: delays uniform in (0, uniform_max_s).
    trace
        For ``trace``: a :class:`DelayTrace` or the path of a CSV.

    Raises
    ------
    ValueError
        Unknown mode or a missing/invalid parameter.
    """
    if mode == "model":
        if params is None or density_per_m2 is None:
            raise ValueError("mode 'model' needs params and density_per_m2")
        return WirelessDelayModel(params, float(density_per_m2), coherence_time_s)
    if mode == "constant":
        if constant_delay_s is None:
            raise ValueError("mode 'constant' needs constant_delay_s")
        return ConstantDelayModel(float(constant_delay_s))
    if mode == "uniform":
        if uniform_max_s is None:
            raise ValueError("mode 'uniform' needs uniform_max_s")
        return UniformDelayModel(float(uniform_max_s))
    if mode == "trace":
        if trace is None:
            raise ValueError("mode 'trace' needs a trace")
        if not isinstance(trace, DelayTrace):
            trace = load_delay_trace(trace)
        return TraceDelayModel(trace)
    raise ValueError(f"unknown mode {mode!r}; expected one of {', '.join(MODES)}")


# --------------------------------------------------------------------------- #
# Statistics
# --------------------------------------------------------------------------- #

# Delay histogram: 0, then 10 log-spaced bins per decade from 1 us to 10 s, then overflow (incl. inf).
HIST_EDGES_S = np.concatenate([[0.0], np.logspace(-6, 1, 71)])


def _hist_bin(delay_s: float) -> int:
    if delay_s < 1e-6:
        return 0
    k = int(math.floor((math.log10(delay_s) + 6.0) * 10.0 + 1e-9)) + 1
    return min(k, HIST_EDGES_S.size - 1)


class LinkStats:
    """Per-link statistics in constant memory.

    Attributes
    ----------
    count : int
        Messages pushed.
    delivered : int
        Messages handed out by :meth:`DelayLine.pop_due`.
    dropped : dict[str, int]
        Messages dropped, by reason (``late``, ``sinr_floor``, ``superseded``: overtaken by a newer
        message on an ordered line, see :class:`DelayLine`).
    within_tau_max : int
        Messages whose drawn (channel) delay was <= ``tau_max_s``, delivered or not.
    """

    def __init__(self, tau_max_s: float | None, model: DelayModel | None = None):
        self.tau_max_s = tau_max_s
        self.model = model
        self.count = 0
        self.delivered = 0
        self.dropped: dict[str, int] = {"late": 0, "sinr_floor": 0, "superseded": 0}
        self.within_tau_max = 0
        self.delivered_within_tau_max = 0
        self.hist_counts = np.zeros(HIST_EDGES_S.size, dtype=np.int64)  # last bin: >= 10 s or inf
        self._sum_delay_s = 0.0
        self._n_finite = 0
        self.max_delay_s = 0.0
        self._sum_distance_m = 0.0
        self._n_distance = 0
        self._sum_hold_s = 0.0

    def record_push(self, delay_s: float, distance_m: float | None) -> None:
        """Account for one pushed message with drawn delay ``delay_s``."""
        self.count += 1
        if distance_m is not None:
            self._sum_distance_m += distance_m
            self._n_distance += 1
        if math.isfinite(delay_s):
            self._sum_delay_s += delay_s
            self._n_finite += 1
            if delay_s > self.max_delay_s:
                self.max_delay_s = delay_s
            k = _hist_bin(delay_s)
        else:
            k = HIST_EDGES_S.size - 1
        self.hist_counts[k] += 1
        if self.tau_max_s is not None and delay_s <= self.tau_max_s:
            self.within_tau_max += 1

    def record_drop(self, reason: str) -> None:
        """Account for one dropped message."""
        self.dropped[reason] = self.dropped.get(reason, 0) + 1

    def record_delivery(self, latency_s: float, drawn_delay_s: float) -> None:
        """Account for one delivered message (``latency_s`` includes any hold for ordering)."""
        self.delivered += 1
        self._sum_hold_s += max(latency_s - drawn_delay_s, 0.0)
        if self.tau_max_s is not None and latency_s <= self.tau_max_s + 1e-12:
            self.delivered_within_tau_max += 1

    @property
    def mean_delay_s(self) -> float:
        """Mean of the finite drawn delays (``nan`` if none)."""
        return self._sum_delay_s / self._n_finite if self._n_finite else math.nan

    @property
    def mean_distance_m(self) -> float:
        """Mean link length over the pushed messages (``nan`` if unknown)."""
        return self._sum_distance_m / self._n_distance if self._n_distance else math.nan

    def reliability(self) -> tuple[float, float]:
        """Observed :math:`\\Pr[\\tau \\le \\tau_{\\max}]` and its binomial standard error.

        Counted on the drawn channel delays of all pushed messages (a message
        dropped by a policy counts as a miss when its delay exceeded τ_max, as
        it always does for ``drop_late``). With a coherence time the draws are
        correlated and the standard error is optimistic.
        """
        n = self.count
        if not n or self.tau_max_s is None:
            return math.nan, math.nan
        p = self.within_tau_max / n
        return p, math.sqrt(max(p * (1.0 - p), 1.0 / n) / n)

    def lemma1(self, distance_m: float | None = None) -> dict | None:
        """Lemma 1 (approx and exact) at ``distance_m`` (default: the mean distance), wireless model only."""
        m = self.model
        d = self.mean_distance_m if distance_m is None else distance_m
        if not isinstance(m, WirelessDelayModel) or self.tau_max_s is None or not d > 0:
            return None
        return {
            "distance_m": d,
            "approx": float(reliability_approx(d, m.density_per_m2, self.tau_max_s, m.params)),
            "exact": float(reliability_exact(d, m.density_per_m2, self.tau_max_s, m.params)),
        }

    def histogram(self) -> dict:
        """Non-empty bins of the delay histogram: ``lo_s``, ``hi_s`` (``inf`` for the overflow) and ``count``."""
        out = []
        for k in np.flatnonzero(self.hist_counts):
            hi = HIST_EDGES_S[k + 1] if k + 1 < HIST_EDGES_S.size else math.inf
            out.append({"lo_s": float(HIST_EDGES_S[k]), "hi_s": float(hi), "count": int(self.hist_counts[k])})
        return {"bins": out}

    def summary(self, model: bool = True) -> dict:
        """All statistics as a JSON-friendly dict (``model=False``: without :meth:`lemma1`, then None)."""
        p, se = self.reliability()
        dropped_total = sum(self.dropped.values())
        return {
            "count": self.count,
            "delivered": self.delivered,
            "dropped": dict(self.dropped),
            "dropped_total": dropped_total,
            "in_flight": self.count - self.delivered - dropped_total,
            "tau_max_s": self.tau_max_s,
            "mean_delay_s": self.mean_delay_s,
            "max_delay_s": self.max_delay_s if self._n_finite else math.nan,
            "mean_order_hold_s": self._sum_hold_s / self.delivered if self.delivered else math.nan,
            "mean_distance_m": self.mean_distance_m,
            "observed_reliability": p,
            "observed_reliability_stderr": se,
            "delivered_within_tau_max": (self.delivered_within_tau_max / self.delivered) if self.delivered else math.nan,
            "lemma1": self.lemma1() if model else None,
            "histogram": self.histogram(),
        }


_COARSE_EDGES_S = (1e-4, 1e-3, 1e-2, 1e-1, 1.0)
_COARSE_LABELS = ("<0.1ms", "0.1-1ms", "1-10ms", "10-100ms", "0.1-1s", ">=1s")


def format_link_summary(name: str, s: dict) -> str:
    """Two text lines for one link's :meth:`LinkStats.summary` (``None`` or ``nan`` shown as n/a).

    Counts, mean/max delay, observed reliability beside Lemma 1 (approx and
    exact at the mean distance) and a coarse delay histogram (decades).
    """

    def ok(x):
        return x is not None and not (isinstance(x, float) and math.isnan(x))

    def ms(x):
        return f"{x * 1e3:.3f} ms" if ok(x) else "n/a"

    def pr(x):
        return f"{x:.4f}" if ok(x) else "n/a"

    tau = s.get("tau_max_s")
    row = (f"  {name}: n {s['count']} delivered {s['delivered']} dropped {s['dropped_total']}"
           f" mean {ms(s['mean_delay_s'])} max {ms(s['max_delay_s'])}"
           f" | P[tau <= {ms(tau)}] observed {pr(s['observed_reliability'])} ± {pr(s['observed_reliability_stderr'])}")
    l1 = s.get("lemma1")
    if l1:
        row += f", Lemma 1 at {l1['distance_m']:.2f} m: approx {l1['approx']:.4f} exact {l1['exact']:.4f}"
    counts = [0] * len(_COARSE_LABELS)
    for b in s.get("histogram", {}).get("bins", []):
        k = sum(1 for e in _COARSE_EDGES_S if b["lo_s"] >= e * (1 - 1e-9))
        counts[k] += b["count"]
    hist = "  ".join(f"{lab} {c}" for lab, c in zip(_COARSE_LABELS, counts))
    return row + f"\n      delays: {hist}"


# --------------------------------------------------------------------------- #
# The delay line
# --------------------------------------------------------------------------- #


class DelayLine:
    """Delay line of one directed link j → i.

    Parameters
    ----------
    model : DelayModel
        Where the delays come from.
    clock : object with ``now() -> float``, optional
        Used when ``now_s`` is not passed to :meth:`push`/:meth:`pop_due`.
    rng : numpy.random.Generator or int or None
        The line's random generator, or a seed for one (see :func:`make_rng`).
    policy : {"deliver_late", "drop_late", "drop_below_sinr_floor"}
        What to do with a late message.
    tau_max_s : float, optional
        The deadline (needed by ``drop_late`` and for the reliability statistics).
    preserve_order : bool
        If true a message is never delivered after one pushed later on this
        line (the receiver sees the messages in send order, some missing); if
        false messages may overtake each other (``latest`` still ignores an
        older one arriving after a newer one).
    overtaken : {"drop", "hold"}
        How an ordered line keeps its order when a message draws a longer
        delay than the ones pushed after it. ``"drop"`` (default): each message
        arrives at its own draw and an older one still in flight when a newer
        one arrives is dropped as ``superseded`` (the newer state replaces it;
        counted in ``stats.dropped``). ``"hold"``: the newer ones wait behind it
        (head-of-line blocking: one 30-s draw delays every later message by up
        to 30 s).
    sinr_floor_db : float, optional
        For ``drop_below_sinr_floor``: messages whose SINR is below it are dropped.
    link : str, optional
        A name (e.g. ``"2->3"``): keys the per-link random stream and the trace rows.
    default_distance_m : float, optional
        Distance used by :meth:`push` when none is given.

    Notes
    -----
    Not thread-safe; one owner (the bridge loop or the proxy loop) drives it.
    """

    def __init__(
        self,
        model: DelayModel,
        clock: Clock | None = None,
        rng: np.random.Generator | int | None = None,
        policy: str = "deliver_late",
        tau_max_s: float | None = None,
        preserve_order: bool = True,
        sinr_floor_db: float | None = None,
        link: str | None = None,
        default_distance_m: float | None = None,
        overtaken: str = "drop",
    ):
        if policy not in POLICIES:
            raise ValueError(f"unknown policy {policy!r}; expected one of {', '.join(POLICIES)}")
        if overtaken not in OVERTAKEN:
            raise ValueError(f"unknown overtaken {overtaken!r}; expected one of {', '.join(OVERTAKEN)}")
        if tau_max_s is not None and not (tau_max_s > 0 and math.isfinite(tau_max_s)):
            raise ValueError(f"tau_max_s must be > 0, got {tau_max_s}")
        if policy == "drop_late" and tau_max_s is None:
            raise ValueError("policy drop_late needs tau_max_s")
        if policy == "drop_below_sinr_floor":
            if sinr_floor_db is None or not math.isfinite(sinr_floor_db):
                raise ValueError("policy drop_below_sinr_floor needs a finite sinr_floor_db")
            if not model.has_sinr:
                raise ValueError(f"policy drop_below_sinr_floor needs mode 'model' (mode {model.mode!r} has no SINR)")
        self.model = model
        self.clock = clock
        self.rng = rng if isinstance(rng, np.random.Generator) else make_rng(rng, link)
        self.policy = policy
        self.tau_max_s = tau_max_s
        self.preserve_order = bool(preserve_order)
        self.overtaken = overtaken
        self._hold = self.preserve_order and overtaken == "hold"  # head-of-line: newer ones wait behind
        self._supersede = self.preserve_order and overtaken == "drop"  # the overtaken one is dropped
        self.sinr_floor = None if sinr_floor_db is None else 10.0 ** (sinr_floor_db / 10.0)
        self.link = link
        self.default_distance_m = default_distance_m
        self._sampler = model.sampler(self.rng, link)
        self._heap: list[tuple[float, int, float, float, Any, Any]] = []  # (due, seq, sent, drawn, kind, payload)
        self._arrived_seq: dict[Any, int] = {}  # per kind: the newest delivered message (overtaken="drop")
        self._seq = 0
        self._last_due = -math.inf
        self._latest: Any = None
        self._latest_seq = -1
        self.stats = LinkStats(tau_max_s, model)

    def _now(self, now_s: float | None) -> float:
        if now_s is not None:
            return float(now_s)
        if self.clock is None:
            raise ValueError("no now_s given and the line has no clock")
        return self.clock.now()

    def push(self, payload: Any, now_s: float | None = None, distance_m: float | None = None,
             kind: Any = None) -> float | None:
        """Enqueue a message sent at ``now_s`` over a link of length ``distance_m``.

        The delay is drawn here. Returns the delivery time (s), or ``None`` if
        the policy dropped the message. ``kind`` (hashable): with
        ``overtaken="drop"`` a message is superseded only by a newer one of
        its kind (the proxy passes the MAVLink message id: a newer HEARTBEAT
        supersedes an older HEARTBEAT, not a COMMAND_ACK); default: one stream.
        """
        now = self._now(now_s)
        d = self.default_distance_m if distance_m is None else distance_m
        draw = self._sampler.draw(now, d)
        delay = draw.delay_s
        self.stats.record_push(delay, d)
        if self.policy == "drop_late" and not delay <= self.tau_max_s:
            self.stats.record_drop("late")
            return None
        if self.policy == "drop_below_sinr_floor" and not draw.sinr >= self.sinr_floor:
            self.stats.record_drop("sinr_floor")
            return None
        if not math.isfinite(delay):  # deliver_late with SINR = 0: the message never arrives
            self.stats.record_drop("late")
            return None
        due = now + delay
        if self._hold:
            if due < self._last_due:
                due = self._last_due
            self._last_due = due
        heapq.heappush(self._heap, (due, self._seq, now, delay, kind, payload))
        self._seq += 1
        return due

    def next_due_s(self) -> float | None:
        """Delivery time of the next message, or ``None`` when the line is empty."""
        return self._heap[0][0] if self._heap else None

    def __len__(self) -> int:
        return len(self._heap)

    def pop_due(self, now_s: float | None = None) -> list:
        """Messages whose delivery time is <= ``now_s``, in delivery order (ties: push order)."""
        return [payload for _, _, payload in self.pop_due_timed(now_s)]

    def pop_due_timed(self, now_s: float | None = None) -> list[tuple[float, float, Any]]:
        """Like :meth:`pop_due` but returns ``(due_s, requested_delay_s, payload)`` per message."""
        now = self._now(now_s)
        h = self._heap
        out = []
        while h and h[0][0] <= now:
            due, seq, sent, drawn, kind, payload = heapq.heappop(h)
            if self._supersede:
                if seq < self._arrived_seq.get(kind, -1):  # a newer one of its kind arrived first: superseded
                    self.stats.record_drop("superseded")
                    continue
                self._arrived_seq[kind] = seq
            self.stats.record_delivery(due - sent, drawn)
            if seq > self._latest_seq:
                self._latest, self._latest_seq = payload, seq
            out.append((due, due - sent, payload))
        return out

    def latest(self, now_s: float | None = None) -> Any:
        """The freshest delivered payload (what the receiver currently knows of the sender), or ``None``.

        Delivers what is due first. "Freshest" is by send order, so with
        ``preserve_order=False`` an old message that arrives late does not
        replace a newer one.
        """
        self.pop_due(now_s)
        return self._latest


# --------------------------------------------------------------------------- #
# Configuration
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class ShimConfig:
    """A validated ``shim:`` section (SI units).

    ``redraw`` is ``"per_packet"`` or ``"coherence_time"`` (then
    ``coherence_time_s`` is set). ``trace_csv`` is resolved relative to the
    config file. ``distance_m`` is the fixed distance the proxy uses until it
    has seen positions on both sides (default: the scenario's follower spacing).
    """

    mode: str
    tau_max_s: float
    density_per_m2: float
    redraw: str
    coherence_time_s: float | None
    policy: str
    sinr_floor_db: float | None
    preserve_order: bool
    seed: int | None
    constant_delay_s: float | None
    uniform_max_s: float | None
    trace_csv: Path | None
    distance_m: float
    link: LinkParams
    model: DelayModel = field(compare=False, repr=False)
    overtaken: str = "drop"

    def delay_line(self, clock: Clock | None = None, link: str | None = None, **overrides: Any) -> DelayLine:
        """A :class:`DelayLine` configured from this section (``overrides`` go to its constructor)."""
        kw: dict[str, Any] = dict(
            policy=self.policy,
            tau_max_s=self.tau_max_s,
            preserve_order=self.preserve_order,
            overtaken=self.overtaken,
            sinr_floor_db=self.sinr_floor_db,
            default_distance_m=self.distance_m,
        )
        kw.update(overrides)
        rng = kw.pop("rng", None)
        if rng is None:
            rng = make_rng(self.seed, link)
        return DelayLine(self.model, clock, rng=rng, link=link, **kw)

    def describe(self) -> dict:
        """The configuration as a JSON-friendly dict."""
        d = self.model.describe()
        d.update(
            tau_max_s=self.tau_max_s,
            policy=self.policy,
            sinr_floor_db=self.sinr_floor_db,
            preserve_order=self.preserve_order,
            overtaken=self.overtaken,
            seed=self.seed,
            distance_m=self.distance_m,
        )
        return d


def shim_config(section: "ShimSection | ShimConfig") -> ShimConfig:
    """The :class:`ShimConfig` (with its delay model) of a validated ``shim:`` section
    (:class:`mavswarm.config.ShimSection`); a ShimConfig is returned as it is.

    Raises
    ------
    ConfigError
        A trace CSV that cannot be read (named by file and line).
    """
    if isinstance(section, ShimConfig):
        return section
    sec = section
    if sec.mode == "trace":
        model: DelayModel = TraceDelayModel(load_delay_trace(sec.trace_csv, str(sec.trace_csv)))
    else:
        model = make_delay_model(sec.mode, params=sec.link, density_per_m2=sec.density_per_m2,
                                 coherence_time_s=sec.coherence_time_s if sec.redraw == "coherence_time" else None,
                                 constant_delay_s=sec.constant_delay_s, uniform_max_s=sec.uniform_max_s)
    return ShimConfig(sec.mode, sec.tau_max_s, sec.density_per_m2, sec.redraw, sec.coherence_time_s, sec.policy,
                      sec.sinr_floor_db, sec.preserve_order, sec.seed, sec.constant_delay_s, sec.uniform_max_s,
                      sec.trace_csv, sec.distance_m, sec.link, model, sec.overtaken)


def parse_shim_section(node: Node, scenario: Scenario, base_dir: str | Path | None = None) -> ShimConfig:
    """Validate a ``shim:`` section (:func:`mavswarm.config.parse_shim_section`) and build its delay model.

    Raises
    ------
    ConfigError
        Naming the file and the key path, e.g. ``m.yaml: shim.policy: expected one of ...``.
    """
    return shim_config(_parse_shim_section(node, scenario, base_dir))


def formation_delay_lines(cfg: ShimConfig | ShimSection, scenario: Scenario, clock: Clock | None = None,
                          leader_id: int = 1) -> dict[tuple[int, int], DelayLine]:
    """The delay lines the paper's control law needs: ``(1, i)`` and ``(j, i)`` for each follower i.

    Keys are ``(src_id, dst_id)``; each line is named ``"src->dst"`` (its random
    stream and its trace rows follow that name).
    """
    cfg = shim_config(cfg)
    lines: dict[tuple[int, int], DelayLine] = {}
    for f in scenario.formation.followers:
        for src in (leader_id, *f.neighbours):
            lines[(src, f.id)] = cfg.delay_line(clock, link=f"{src}->{f.id}")
    return lines


def load_shim_model(path: str | Path) -> tuple[Scenario, ShimConfig]:
    """Load a standalone model file for ``mavswarm shim --model``.

    The file is a scenario YAML with an optional ``shim:`` section, or only a
    ``shim:`` section (the embedded paper scenario then supplies the link).

    Raises
    ------
    ConfigError
        As :func:`mavswarm.config.load_scenario` and :func:`parse_shim_section`.
    """
    from . import config as _config

    source = str(path)
    text = _config.read_config_text(path, source)
    data = parse_yaml(text, source)
    if data is None:
        raise ConfigError(source, "", "the file is empty; expected a scenario and/or a shim: section")
    if not isinstance(data, dict):
        raise ConfigError(source, "", "expected a mapping at the top level")
    shim_value = data.pop("shim", {})
    if data:
        try:
            scenario = _config._build(Node(data, source))
        except ConfigError:
            raise
        except ValueError as exc:
            raise ConfigError(source, "", str(exc)) from None
    else:
        scenario = load_scenario()
    try:
        cfg = parse_shim_section(Node(shim_value, source, "shim"), scenario, Path(source).parent)
    except ConfigError:
        raise
    except ValueError as exc:
        raise ConfigError(source, "shim", str(exc)) from None
    return scenario, cfg
