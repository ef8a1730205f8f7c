"""Impairment: statistics over >= 100k draws against the configured values (expected quantiles
from scipy.stats), determinism, order independence, the delay queue, counters and spec errors.

Tolerances are stated per test: 5 standard errors of the estimator, so a correct model fails
with probability < 1e-6 per check, while e.g. a 10 % error in a rate is caught."""

from __future__ import annotations

import json
import math
import random
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

from messages.errors import UserError
from messages.impairment import (
    GE_EPOCH,
    DelayQueue,
    ImpairedInbox,
    ImpairmentSpec,
    LinkCounters,
    LinkModel,
    LinkSpec,
    link_models,
)

N = 200_000  # draws per statistic


def _runs(lost: np.ndarray, value: bool) -> np.ndarray:
    """Lengths of the maximal runs of `value` in a boolean array."""
    d = np.diff(np.concatenate(([0], (lost == value).astype(np.int8), [0])))
    return np.flatnonzero(d == -1) - np.flatnonzero(d == 1)


def _losses(spec: LinkSpec, n: int = N, seed: int = 11, stream: str = "veh.1") -> np.ndarray:
    m = LinkModel(spec, seed, "uplink")
    return np.fromiter((m.lost(stream, k) for k in range(n)), dtype=bool, count=n)


@pytest.mark.parametrize("rate", [0.01, 0.1, 0.4])
def test_bernoulli_loss_rate_and_independence(rate):
    lost = _losses(LinkSpec(loss="bernoulli", loss_rate=rate))
    se = math.sqrt(rate * (1 - rate) / N)
    assert abs(lost.mean() - rate) < 5 * se
    # independent: P(lost | previous lost) == rate, and mean burst 1 / (1 - rate)
    cond = lost[1:][lost[:-1]].mean()
    assert abs(cond - rate) < 5 * math.sqrt(rate * (1 - rate) / lost[:-1].sum())
    bursts = _runs(lost, True)
    mean_b = 1 / (1 - rate)
    assert abs(bursts.mean() - mean_b) < 5 * math.sqrt(rate) / (1 - rate) / math.sqrt(len(bursts))


@pytest.mark.parametrize("rate, burst", [(0.1, 4.0), (0.02, 2.0), (0.3, 10.0), (0.2, 1.5)])
def test_gilbert_elliott_loss_rate_and_mean_burst(rate, burst):
    spec = LinkSpec(loss="gilbert_elliott", loss_rate=rate, burst_len=burst)
    lost = _losses(spec)
    p_bg = 1 / burst
    p_gb = p_bg / (1 / rate - 1)
    lam = 1 - p_gb - p_bg  # lag-1 autocorrelation of the chain
    se_rate = math.sqrt(rate * (1 - rate) / N * (1 + lam) / (1 - lam))
    assert abs(lost.mean() - rate) < 5 * se_rate, (lost.mean(), rate, se_rate)
    bursts = _runs(lost, True)  # geometric with mean B = 1/p_bg
    se_b = math.sqrt(burst * (burst - 1)) / math.sqrt(len(bursts))
    assert abs(bursts.mean() - burst) < 5 * se_b + 1e-12, (bursts.mean(), burst)
    if burst > 1:
        share_1 = (bursts == 1).mean()  # P(burst length 1) = p_bg
        assert abs(share_1 - p_bg) < 5 * math.sqrt(p_bg * (1 - p_bg) / len(bursts))
    gaps = _runs(lost, False)[1:-1]  # geometric with mean 1/p_gb (edges are censored)
    se_g = math.sqrt((1 / p_gb) * (1 / p_gb - 1)) / math.sqrt(len(gaps))
    assert abs(gaps.mean() - 1 / p_gb) < 5 * se_g


def test_gilbert_elliott_spec_probabilities():
    s = LinkSpec(loss="gilbert_elliott", loss_rate=0.1, burst_len=4)
    assert s.ge_p_bg == 0.25 and math.isclose(s.ge_p_gb, 0.25 / 9)


DELAYS = [
    (LinkSpec(latency_s=0.02, jitter_s=0.005, jitter_dist="normal"),
     stats.truncnorm(a=(0 - 0.02) / 0.005, b=np.inf, loc=0.02, scale=0.005)),
    (LinkSpec(latency_s=0.005, jitter_s=0.01, jitter_dist="normal"),  # heavily truncated at 0
     stats.truncnorm(a=(0 - 0.005) / 0.01, b=np.inf, loc=0.005, scale=0.01)),
    (LinkSpec(latency_s=0.05, jitter_s=0.02, jitter_dist="uniform"), stats.uniform(loc=0.03, scale=0.04)),
    (LinkSpec(latency_s=0.01, jitter_s=0.03, jitter_dist="exponential"), stats.expon(loc=0.01, scale=0.03)),
]


@pytest.mark.parametrize("spec, dist", DELAYS, ids=["normal", "normal_truncated", "uniform", "exponential"])
def test_latency_quantiles_match_scipy(spec, dist):
    m = LinkModel(spec, 5, "downlink")
    d = np.fromiter((m.delay("veh.1", k) for k in range(N)), dtype=float, count=N)
    assert d.min() >= 0.0
    for q in (0.01, 0.1, 0.5, 0.9, 0.99):
        x_q = dist.ppf(q)
        se = math.sqrt(q * (1 - q) / N) / dist.pdf(x_q)  # asymptotic s.e. of a sample quantile
        assert abs(np.quantile(d, q) - x_q) < 5 * se, (q, np.quantile(d, q), x_q, se)
    assert abs(d.mean() - dist.mean()) < 5 * dist.std() / math.sqrt(N)
    assert stats.kstest(d, dist.cdf).pvalue > 1e-6
    if spec.jitter_dist == "normal":
        assert (d == 0.0).mean() < 1e-4  # conditioned, not clipped: no atom at 0


def test_fixed_latency_without_jitter():
    m = LinkModel(LinkSpec(latency_s=0.03), 1, "uplink")
    assert {m.delay("a", k) for k in range(1000)} == {0.03}
    assert m.fate("a", 3) == 0.03


GE = LinkSpec(latency_s=0.02, jitter_s=0.01, loss="gilbert_elliott", loss_rate=0.15, burst_len=3)


def _fates(model: LinkModel, seqs, stream="veh.7"):
    return {k: model.fate(stream, k) for k in seqs}


def test_same_seed_same_draws_other_seed_link_or_stream_differ():
    seqs = range(20_000)
    a = _fates(LinkModel(GE, 99, "uplink"), seqs)
    assert a == _fates(LinkModel(GE, 99, "uplink"), seqs)
    for other in (LinkModel(GE, 98, "uplink"), LinkModel(GE, 99, "downlink")):
        b = _fates(other, seqs)
        assert sum(a[k] != b[k] for k in seqs) > 0.5 * len(seqs)  # delays differ nearly everywhere
    c = _fates(LinkModel(GE, 99, "uplink"), seqs, stream="veh.8")
    lost_a = np.array([a[k] is None for k in seqs])
    lost_c = np.array([c[k] is None for k in seqs])
    assert abs(np.corrcoef(lost_a, lost_c)[0, 1]) < 0.05  # independent streams


def test_order_independence_and_gaps():
    seqs = list(range(GE_EPOCH - 3000, GE_EPOCH + 3000)) + list(range(3 * GE_EPOCH - 50, 3 * GE_EPOCH + 50))
    ref = _fates(LinkModel(GE, 3, "uplink"), seqs)  # in order
    shuffled = seqs[:]
    random.Random(0).shuffle(shuffled)
    assert _fates(LinkModel(GE, 3, "uplink"), shuffled) == ref
    sparse = seqs[::7]  # gaps advance the chain: a receiver that sees only some seqs agrees
    assert _fates(LinkModel(GE, 3, "uplink"), sparse) == {k: ref[k] for k in sparse}
    backwards = _fates(LinkModel(GE, 3, "uplink"), seqs[::-1])
    assert backwards == ref


def test_draws_are_the_same_in_another_process():
    code = (
        "import json; from messages.impairment import LinkModel, LinkSpec;"
        "s = LinkSpec(latency_s=0.02, jitter_s=0.01, loss='gilbert_elliott', loss_rate=0.15, burst_len=3);"
        "m = LinkModel(s, 3, 'uplink'); print(json.dumps([m.fate('veh.7', k) for k in range(5000)]))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"PYTHONHASHSEED": "12345", "PATH": "/usr/bin:/bin"})
    m = LinkModel(GE, 3, "uplink")
    assert json.loads(out.stdout) == [m.fate("veh.7", k) for k in range(5000)]


# ---- delay queue and counters ---------------------------------------------------------------------


def test_delay_queue_orders_by_due_then_stream_then_seq():
    q: DelayQueue[str] = DelayQueue()
    items = [(1.0, "b", 2), (1.0, "a", 5), (0.5, "z", 1), (1.0, "a", 3), (2.0, "a", 0)]
    for due, stream, seq in random.Random(1).sample(items, len(items)):
        q.push(f"{stream}{seq}", due, stream, seq)
    assert [e[4] for e in q.pop_due_entries(1.0)] == ["z1", "a3", "a5", "b2"]
    assert q.next_due() == 2.0 and len(q) == 1
    assert q.pop_due_entries(1.99) == []


def test_inbox_counts_drops_delivery_and_lateness_in_sim_time():
    spec = LinkSpec(latency_s=0.1, jitter_s=0.05, loss="bernoulli", loss_rate=0.2)
    model = LinkModel(spec, 21, "downlink")
    inbox: ImpairedInbox[int] = ImpairedInbox(model, LinkCounters())
    n, deadline_after = 5000, 0.12
    for k in range(n):
        inbox.push(k, "veh.1", k, sent_time=0.1 * k, deadline=0.1 * k + deadline_after)
    c = inbox.counters.as_dict()
    assert c["received"] == n and c["dropped"] + c["pending"] == n
    out = []
    while (due := inbox.next_due()) is not None:  # deliver each message exactly at its due time
        out += inbox.pop_due(due)
    c = inbox.counters.as_dict()
    assert c["received"] == c["dropped"] + c["delivered"] and c["pending"] == 0
    # independent expectation from the model itself, per seq
    fates = [model.fate("veh.1", k) for k in range(n)]
    assert sorted(out) == [k for k in range(n) if fates[k] is not None]
    assert c["late"] == sum(1 for f in fates if f is not None and f > deadline_after)
    # and the late share is what the truncated normal says: P(delay > 0.12)
    p_late = stats.truncnorm(a=-0.1 / 0.05, b=np.inf, loc=0.1, scale=0.05).sf(deadline_after)
    assert abs(c["late"] / c["delivered"] - p_late) < 5 * math.sqrt(p_late * (1 - p_late) / c["delivered"])
    # messages come out in (due, stream, seq) order
    assert out == sorted(out, key=lambda k: (0.1 * k + fates[k], k))


def test_ideal_inbox_passes_everything_in_send_order():
    inbox: ImpairedInbox[int] = ImpairedInbox(None)
    for k in (3, 1, 2):
        inbox.push(k, "a", k, sent_time=float(k))
    assert inbox.pop_due(2.5) == [1, 2]
    assert inbox.pop_due(10.0) == [3]


def test_link_models_of_a_spec():
    up, down = link_models(ImpairmentSpec.from_dict({"uplink": {"loss": "bernoulli", "loss_rate": 0.5}}), 4)
    assert (up.name, down.name) == ("uplink", "downlink")
    assert down.spec.ideal and not up.spec.ideal


# ---- spec errors: one line naming the field ----------------------------------------------------


@pytest.mark.parametrize(
    "d, field",
    [
        ({"uplink": {"loss": "bernoulli", "loss_rate": 1.5}}, "impairment.uplink.loss_rate"),
        ({"uplink": {"loss": "bernoulli", "loss_rate": -0.1}}, "impairment.uplink.loss_rate"),
        ({"uplink": {"loss": "bernoulli", "loss_rate": 1.0}}, "impairment.uplink.loss_rate"),
        ({"uplink": {"loss": "bernoulli", "loss_rate": "high"}}, "impairment.uplink.loss_rate"),
        ({"uplink": {"loss_rate": 0.1}}, "impairment.uplink.loss_rate"),
        ({"downlink": {"latency_s": -1}}, "impairment.downlink.latency_s"),
        ({"downlink": {"latency_s": math.nan}}, "impairment.downlink.latency_s"),
        ({"downlink": {"latency_s": True}}, "impairment.downlink.latency_s"),
        ({"downlink": {"jitter_s": 100}}, "impairment.downlink.jitter_s"),
        ({"downlink": {"jitter_dist": "pareto"}}, "impairment.downlink.jitter_dist"),
        ({"downlink": {"jitter_dist": "uniform", "latency_s": 0.01, "jitter_s": 0.02}}, "impairment.downlink.jitter_s"),
        ({"downlink": {"loss": "bursty"}}, "impairment.downlink.loss"),
        ({"downlink": {"loss": "gilbert_elliott", "loss_rate": 0.1, "burst_len": 0.5}}, "impairment.downlink.burst_len"),
        ({"downlink": {"loss": "gilbert_elliott", "loss_rate": 0.6, "burst_len": 1}}, "impairment.downlink.loss_rate"),
        ({"downlink": {"loss": "bernoulli", "loss_rate": 0.1, "burst_len": 3}}, "impairment.downlink.burst_len"),
        ({"downlink": {"latency": 0.1}}, "impairment.downlink.latency"),
        ({"sidelink": {}}, "impairment.sidelink"),
        ({"uplink": [1, 2]}, "impairment.uplink"),
        ("fast", "impairment"),
    ],
)
def test_bad_specs_fail_with_one_line_naming_the_field(d, field):
    with pytest.raises(UserError) as info:
        ImpairmentSpec.from_dict(d)
    assert info.value.field == field
    assert str(info.value).startswith(f"{field}: expected ") and "\n" not in str(info.value)


def test_good_spec_round_trips_and_ints_become_floats():
    d = {"uplink": {"latency_s": 0.02, "jitter_s": 0.005, "jitter_dist": "normal", "loss": "gilbert_elliott",
                    "loss_rate": 0.05, "burst_len": 3}, "downlink": {"latency_s": 1}}
    spec = ImpairmentSpec.from_dict(d)
    assert ImpairmentSpec.from_dict(spec.to_dict()) == spec
    assert spec.downlink.latency_s == 1.0 and isinstance(spec.downlink.latency_s, float)
    assert ImpairmentSpec.from_dict(None) == ImpairmentSpec()


def test_a_command_due_exactly_at_its_deadline_is_not_late():
    """Lockstep pops at t + 1e-9; a 0.3 s delay against a 0.3 s validity arrives on time (the agent
    applies it as fresh), so it must not count as late; 0.1 s beyond it does."""
    from messages.impairment import ImpairedInbox, LinkModel, LinkSpec

    inbox = ImpairedInbox(LinkModel(LinkSpec(latency_s=0.3), 1, "downlink"))
    for seq, t in enumerate((12.0, 12.1)):  # sent at t, valid until t + 0.3
        inbox.push(f"c{seq}", "m000001", seq, t, deadline=t + 0.3)
    assert inbox.pop_due(12.3 + 1e-9) == ["c0"]
    assert inbox.counters.as_dict()["late"] == 0
    assert inbox.pop_due(12.4 + 1e-9) == ["c1"]
    inbox.push("c2", "m000001", 2, 12.2, deadline=12.4)  # due 12.5, valid until 12.4
    assert inbox.pop_due(12.5 + 1e-9) == ["c2"]
    assert inbox.counters.as_dict()["late"] == 1
