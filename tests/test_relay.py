"""The fault relay on 127.0.0.1: loss, delay with jitter, duplication,
reordering and blackouts, each counted and seen at the far end."""

import socket
import threading
import time

import numpy as np
import pytest

from fleet.relay import FaultRelay, Faults
from mpf_outer.errors import ConfigError


class Pair:
    """A server socket, a client socket, and the relay between them (running in its thread)."""

    def __init__(self, up=Faults(), down=Faults()):
        self.server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.server.bind(("127.0.0.1", 0))
        self.server.settimeout(0.5)
        self.relay = FaultRelay(self.server.getsockname(), up=up, down=down).start()
        self.client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.client.bind(("127.0.0.1", 0))

    def send(self, n, spacing_s=0.002):
        """Send n numbered datagrams while a thread reads (and stamps) what arrives at the server."""
        self.got = []
        self._quiet = threading.Event()

        def reader():
            self.server.settimeout(0.5)
            while True:
                try:
                    data, _ = self.server.recvfrom(100)
                except socket.timeout:
                    if self._quiet.is_set():
                        return
                    continue
                self.got.append((int.from_bytes(data, "big"), time.monotonic()))
        th = threading.Thread(target=reader, daemon=True)
        th.start()
        t = {}
        for k in range(n):
            t[k] = time.monotonic()
            self.client.sendto(k.to_bytes(4, "big"), ("127.0.0.1", self.relay.port))
            time.sleep(spacing_s)
        self._reader = th
        return t

    def receive(self, quiet_s=0.5):
        self._quiet.set()
        self._reader.join(timeout=10)
        return self.got

    def close(self):
        self.relay.close()
        self.server.close()
        self.client.close()


@pytest.fixture
def pair_factory():
    made = []

    def make(**kw):
        p = Pair(**kw)
        made.append(p)
        return p
    yield make
    for p in made:
        p.close()


def test_loss_drops_what_it_counts(pair_factory):
    p = pair_factory(up=Faults(loss=0.3, seed=4))
    p.send(1000)
    got = p.receive()
    st = p.relay.up.stats
    assert st.received == 1000 and st.dropped + st.sent == 1000
    assert len(got) == st.sent and 0.25 < st.dropped / 1000 < 0.35


def test_delay_and_jitter(pair_factory):
    p = pair_factory(up=Faults(delay_s=0.2, jitter_s=0.05))
    sent = p.send(50, spacing_s=0.01)
    got = p.receive(quiet_s=0.6)
    delays = sorted(t - sent[k] for k, t in got)
    assert len(got) == 50
    assert delays[0] > 0.195                                  # never earlier than the delay
    assert delays[-1] < 0.25 + 0.3                            # nor held past delay + jitter (+ a busy machine)
    assert np.percentile(delays, 90) - np.percentile(delays, 10) > 0.02      # and the jitter is there


def test_duplicates_and_reordering(pair_factory):
    p = pair_factory(up=Faults(duplicate=0.2, reorder=0.2, reorder_s=0.05, seed=2))
    p.send(300)
    order = [k for k, _ in p.receive()]
    st = p.relay.up.stats
    assert len(order) == 300 + st.duplicated and st.duplicated > 30
    inversions = sum(1 for a, b in zip(order, order[1:]) if b < a)
    assert st.reordered > 30 and inversions > 20
    assert sorted(set(order)) == list(range(300))


def test_a_blackout_silences_then_the_link_comes_back_both_ways(pair_factory):
    p = pair_factory(up=Faults(blackouts=((0.3, 0.8),)), down=Faults())
    sent = p.send(100, spacing_s=0.01)                       # 0 .. 1 s after the relay started
    got = {k for k, _ in p.receive()}
    t0 = p.relay._t0
    # The relay judges by the time it reads a datagram, a little after it was sent: a datagram sent
    # just before an edge may fall on either side of it, so only those clear of the edges are asserted.
    edge_s = 0.05
    silent = {k for k, t in sent.items() if 0.3 <= t - t0 < 0.8 - edge_s}
    heard = {k for k, t in sent.items() if t - t0 < 0.3 - edge_s or t - t0 >= 0.8}
    assert got.isdisjoint(silent) and heard <= got
    assert p.relay.up.stats.blacked_out == 100 - len(got) and len(silent) <= 100 - len(got) < len(silent) + 10
    # replies reach the client through the down direction
    p.server.sendto(b"back", ("127.0.0.1", p.relay.upstream.getsockname()[1]))
    p.client.settimeout(1.0)
    assert p.client.recvfrom(10)[0] == b"back"


@pytest.mark.parametrize("kw, match", [({"loss": 1.5}, "loss"), ({"delay_s": -1.0}, "delay_s"),
                                       ({"blackouts": ((5.0, 1.0),)}, "blackouts")])
def test_bad_faults_are_refused(kw, match):
    with pytest.raises(ConfigError, match=match):
        Faults(**kw)


# -- the scenario's own links, under a run's faults (sitl.network.link_directions) ------------------

def test_a_chain_of_one_layer_draws_as_that_layer_and_layers_compose():
    from sitl.network import FaultChain, FaultDirection

    f = Faults(loss=0.3, delay_s=0.1, jitter_s=0.05, duplicate=0.1, seed=5)
    one, chain = FaultDirection(f), FaultChain([FaultDirection(f)])
    assert all(one.schedule(k * 0.1, k * 0.1) == chain.schedule(k * 0.1, k * 0.1) for k in range(500))
    two = FaultChain([FaultDirection(Faults(delay_s=0.2, seed=1)),
                      FaultDirection(Faults(delay_s=0.1, blackouts=((10.0, 20.0),), seed=2))])
    assert two.schedule(1.0, 1.0) == [pytest.approx(1.3)]       # the delays add
    assert two.schedule(9.85, 9.85) == []                       # into the second at 10.05 s: its blackout
    lossy = FaultChain([FaultDirection(Faults(loss=0.5, seed=3)), FaultDirection(Faults(loss=0.5, seed=4))])
    kept = sum(bool(lossy.schedule(float(t), float(t))) for t in range(4000))
    assert 0.2 < kept / 4000 < 0.3                              # 1 - (1 - 0.5)(1 - 0.5) lost
    assert lossy.stats.received == 4000 and lossy.stats.dropped == 4000 - kept
    assert FaultChain([]).schedule(3.0, 3.0) == [3.0]


def test_the_scenarios_own_links_lie_under_a_runs_faults_each_vehicle_drawing_its_own():
    from fleet.loopback import scenario_links
    from fleet.scenario import load_scenario
    from sitl.network import link_directions

    # section 4.1's 0.1 s on the paper's messages (paper-exp1, and every built-in that extends it)
    exp1 = scenario_links(load_scenario("paper-exp1"))
    assert {k: (up, (down.loss, down.delay_s, down.jitter_s)) for k, (up, down) in exp1.items()} == \
        {"mesh": (None, (0.0, 0.1, 0.0)), "target": (None, (0.0, 0.1, 0.0))}
    ring = scenario_links(load_scenario("ring5-strong-current"))
    assert ring["mesh"][1].loss == 0.1 and ring["target"][1].loss == 0.0   # (a fix's loss: the target's own)
    quiet = load_scenario("paper-exp1").with_overrides(patch={"communication": {"delay_s": 0.0},
                                                              "target_fixes": {"delay_s": 0.0}})
    assert scenario_links(quiet) == {}                          # nothing to lay: a run exactly as before
    links = link_directions({"mesh:2": Faults(blackouts=((0.0, 5.0),))}, [1, 2, 3], {"mesh": ring["mesh"]})
    assert set(links) == {("mesh", 1), ("mesh", 2), ("mesh", 3)}
    assert [len(c.layers) for c in links[("mesh", 2)]] == [1, 2] and [len(c.layers) for c in links[("mesh", 1)]] == [0, 1]
    d1, d3 = links[("mesh", 1)][1], links[("mesh", 3)][1]
    assert [bool(d1.schedule(float(t), float(t))) for t in range(300)] != \
        [bool(d3.schedule(float(t), float(t))) for t in range(300)]


def test_the_in_process_mavlink_fleet_loses_the_scenarios_messages_as_the_simulation_does():
    """ring5-strong-current's 10 % message loss: on each node's mesh link toward it (the hub's
    forward to each neighbour), as the simulation loses each directed edge's; it used to be run
    without it over MAVLink."""
    from fleet.memfleet import MemFleet
    from fleet.scenario import load_scenario

    run = MemFleet(load_scenario("ring5-strong-current")).run(120.0)
    for vid in range(1, 6):
        down = run.links[f"mesh:{vid}"]["down"]
        assert down["received"] > 200 and 0.05 < down["dropped"] / down["received"] < 0.15, (vid, down)
        assert run.links[f"mesh:{vid}"]["up"]["dropped"] == 0
