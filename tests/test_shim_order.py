"""An ordered delay line keeps its order without head-of-line blocking: one message that draws a huge delay
(a deep fade: tens of seconds at very low SINR) is superseded by the newer ones, which arrive at their own draws."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavswarm.config import ConfigError, Node
from mavswarm.shim import DelayLine, DelayTrace, make_delay_model, parse_shim_section

PERIOD_S = 0.05  # a 20-Hz state stream
N_MSG = 200


def _one_deep_fade() -> DelayTrace:
    """Message 0 draws 30 s; every later one 10 ms (trace rows: t_s from the line's first message)."""
    return DelayTrace(np.array([0.0, 1e-3]), np.array([30.0, 0.010]), None)


def _stream(line: DelayLine, until_s: float = 40.0, step_s: float = 0.01) -> list[tuple[float, int, float]]:
    """Push N_MSG messages every PERIOD_S and poll every ``step_s`` until ``until_s``: (delivered at, msg, age)."""
    got = []
    for k in range(int(until_s / step_s) + 1):
        now = k * step_s
        i = round(now / PERIOD_S)
        if i < N_MSG and abs(now - i * PERIOD_S) < step_s / 2:
            line.push(i, now)
        for due, age, payload in line.pop_due_timed(now):
            got.append((due, payload, age))
    return got


def test_one_30_s_draw_does_not_delay_the_following_messages_and_is_counted_as_superseded():
    line = DelayLine(make_delay_model("trace", trace=_one_deep_fade()), preserve_order=True, tau_max_s=0.0182)
    got = _stream(line)
    msgs = [m for _, m, _ in got]
    assert msgs == list(range(1, N_MSG))  # in send order, message 0 missing
    assert all(age == pytest.approx(0.010) for _, _, age in got)  # each at its own draw: no hold
    s = line.stats.summary()
    assert s["dropped"]["superseded"] == 1 and s["dropped_total"] == 1 and s["in_flight"] == 0
    assert s["delivered"] == N_MSG - 1 and s["mean_order_hold_s"] == pytest.approx(0.0, abs=1e-12)
    assert s["max_delay_s"] == pytest.approx(30.0)  # the draw is still in the channel statistics
    assert s["observed_reliability"] == pytest.approx((N_MSG - 1) / N_MSG)


def test_overtaken_hold_is_the_ordered_links_head_of_line_blocking():
    line = DelayLine(make_delay_model("trace", trace=_one_deep_fade()), preserve_order=True, overtaken="hold")
    got = _stream(line)
    assert [m for _, m, _ in got] == list(range(N_MSG))  # nothing lost ...
    assert all(due >= 30.0 for due, _, _ in got)  # ... but every message waited for the deep fade
    assert got[1][2] == pytest.approx(30.0 - PERIOD_S)  # message 1: 29.95 s old on arrival
    assert line.stats.summary()["dropped"]["superseded"] == 0


def test_unordered_line_delivers_the_old_message_late_and_latest_ignores_it():
    line = DelayLine(make_delay_model("trace", trace=_one_deep_fade()), preserve_order=False)
    got = _stream(line)
    assert got[-1][1] == 0 and got[-1][2] == pytest.approx(30.0)  # arrives after all the others
    assert line.latest(40.0) == N_MSG - 1 and line.stats.dropped["superseded"] == 0


def test_wireless_model_at_very_low_sinr_each_delivered_message_is_at_its_own_draw(link):
    # a dense interferer field at 10 m: the delay's tail reaches seconds to tens of seconds
    model = make_delay_model("model", params=link, density_per_m2=0.5)
    line = DelayLine(model, rng=7, preserve_order=True, tau_max_s=0.0182)
    drawn: dict[int, float] = {}
    delivered = []
    for k in range(4000):
        now = k * PERIOD_S
        due = line.push(k, now, distance_m=10.0)
        if due is not None:
            drawn[k] = due - now
        delivered += [(m, age) for _, age, m in line.pop_due_timed(now)]
    delivered += [(m, age) for _, age, m in line.pop_due_timed(math.inf)]
    assert max(drawn.values()) > 10.0  # the case: a draw of more than 10 s
    seq = [m for m, _ in delivered]
    assert seq == sorted(seq)  # never an older message after a newer one
    assert all(age == pytest.approx(drawn[m]) for m, age in delivered)  # never held behind another
    s = line.stats.summary()
    assert s["dropped"]["superseded"] == len(drawn) - len(delivered) > 0
    assert s["count"] == s["delivered"] + s["dropped_total"]  # every message accounted for, why in dropped


def test_a_message_is_superseded_only_by_a_newer_one_of_its_kind():
    # kind (the proxy's MAVLink message id): a 30-s COMMAND_ACK is not superseded by the HEARTBEATs after it
    line = DelayLine(make_delay_model("trace", trace=_one_deep_fade()), preserve_order=True)
    line.push("ack", 0.0, kind=77)
    for k in range(1, 5):
        line.push(f"hb{k}", 0.05 * k, kind=0)
    line.push("ack2", 0.3, kind=77)
    assert line.pop_due(1.0) == ["hb1", "hb2", "hb3", "hb4", "ack2"]
    assert line.pop_due(31.0) == [] and line.stats.dropped["superseded"] == 1  # the old ack: a newer ack came
    line2 = DelayLine(make_delay_model("trace", trace=_one_deep_fade()), preserve_order=True)
    line2.push("ack", 0.0, kind=77)
    line2.push("hb", 0.05, kind=0)
    assert line2.pop_due(1.0) == ["hb"] and line2.pop_due(31.0) == ["ack"]  # late, but not lost
    assert line2.stats.dropped["superseded"] == 0


def test_shim_section_overtaken(paper):
    cfg = parse_shim_section(Node({"mode": "model"}, "x.yaml", "shim"), paper)
    assert cfg.preserve_order and cfg.overtaken == "drop" and cfg.delay_line().overtaken == "drop"
    assert cfg.describe()["overtaken"] == "drop"
    held = parse_shim_section(Node({"overtaken": "hold"}, "x.yaml", "shim"), paper)
    assert held.delay_line()._hold
    with pytest.raises(ConfigError, match=r"x\.yaml: shim\.overtaken: expected one of drop, hold"):
        parse_shim_section(Node({"overtaken": "queue"}, "x.yaml", "shim"), paper)
    with pytest.raises(ConfigError, match=r"shim\.overtaken: overtaken is only used with preserve_order: true"):
        parse_shim_section(Node({"overtaken": "drop", "preserve_order": False}, "x.yaml", "shim"), paper)
    with pytest.raises(ValueError, match="unknown overtaken"):
        DelayLine(make_delay_model("constant", constant_delay_s=0.0), overtaken="late")


def test_closed_loop_converges_on_the_default_ordered_line_where_holding_did_not(paper):
    from test_shim import _closed_loop

    sec = {"mode": "model", "density_per_m2": 5e-2, "seed": 2}  # preserve_order: true (default), deliver_late
    err, links = _closed_loop(paper, sec)
    assert np.abs(err[-500:]).max() < 1e-3 * np.abs(err[0]).max()
    assert sum(line.stats.dropped["superseded"] for line in links.values()) > 0
    err_hold, _ = _closed_loop(paper, {**sec, "overtaken": "hold"})
    assert np.abs(err_hold[-500:]).max() > 0.1  # the ordered link stalled behind its deep fades
