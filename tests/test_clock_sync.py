"""Clock synchronisation: the estimator alone, then a skewed client against a real server."""

from __future__ import annotations

import random

from bench.clock_sync import OFFSET_NS, measure, p99
from protocol.clocksync import ClockEstimator, Probe

S = 1_000_000_000


def synthetic_bursts(*, offset: int, drift: float, bursts: int, seed: int):
    """Probes from a client whose clock reads server * (1 + drift) + offset, over a link of
    0.2 ms each way with 50-300 ms spikes on 10 % of messages, in either direction."""
    rng = random.Random(seed)
    spike = lambda: rng.randint(50, 300) * 1_000_000 if rng.random() < 0.1 else 0  # noqa: E731
    client = lambda server: round(server * (1 + drift)) + offset  # noqa: E731
    server_time = 1_000 * S
    for _ in range(bursts):
        probes = []
        for _ in range(8):
            t0 = client(server_time)
            t1 = server_time + 200_000 + spike()
            t2 = t1 + 20_000
            server_time = t2 + 200_000 + spike()
            probes.append(Probe(t0, t1, t2, client(server_time)))
        yield probes
        server_time += 2 * S
    yield client  # the mapping to check against


def test_min_rtt_probes_and_a_drift_fit_recover_offset_and_drift_despite_spikes():
    estimator = ClockEstimator()
    *bursts, client = synthetic_bursts(offset=OFFSET_NS, drift=50e-6, bursts=10, seed=1)
    for burst in bursts:
        estimate = estimator.add_burst(burst)
    assert abs(estimate.drift_ppm + 50) < 1  # server runs slower than this client: -50 ppm
    for server in (1_010 * S, 1_020 * S, 1_025 * S):
        assert abs(estimate.to_server(client(server)) - server) < 100_000  # 0.1 ms


def test_one_burst_gives_an_offset_without_drift():
    estimator = ClockEstimator()
    (burst, client) = synthetic_bursts(offset=-7 * S, drift=0.0, bursts=1, seed=2)
    estimate = estimator.add_burst(burst)
    assert estimate.drift_ppm == 0.0
    assert abs(estimate.to_server(client(1_000 * S)) - 1_000 * S) < 50_000


def test_a_skewed_drifting_client_is_mapped_to_the_server_clock_within_a_few_ms(tmp_path):
    errors = measure(seconds=6.0, seed=3)
    assert len(errors) > 100
    # The benchmark shows p99 well under 1 ms here; this bound leaves room for a loaded machine.
    assert p99(errors) < 5.0, f"p99 {p99(errors):.3f} ms"
