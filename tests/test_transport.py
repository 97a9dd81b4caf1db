"""Integration tests of common.transport.session.Transport over real Zenoh.

Everything runs on 127.0.0.1 with free ports and run ids unique to this test
process; no mocks.  The whole file takes ~10 s (the slowest parts are the
1 s delayed listener of the connect-before-listen test and the start of the
child process of the SIGKILL test).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.errors import ParticipantDied, TransportError, TransportTimeout
from common.transport.session import Transport, free_tcp_port, local_endpoint

PROJECT_ROOT = Path(__file__).resolve().parents[1]

# Time allowed for peers to find each other on loopback.  Measured: < 0.1 s
# when the listener is already up, <= ~0.5 s (the connect retry period cap)
# when it comes up later; 15 s only matters on a badly overloaded machine.
STARTUP = 15.0


def _run_id(name: str) -> str:
    """Run id unique to this test process and test (deterministic, no RNG)."""
    return f"test-{os.getpid()}-{name}"


@pytest.fixture
def transports():
    """Factory of Transports that are all closed at teardown."""
    made: list[Transport] = []

    def make(*args, **kwargs) -> Transport:
        t = Transport(*args, **kwargs)
        made.append(t)
        return t

    yield make
    for t in reversed(made):
        t.close()


def _arrays(rng: np.random.Generator, i: int) -> dict:
    """Message i: arrays of several dtypes and shapes, some depending on i."""
    return {
        "i": i,
        "t": i * 1e-3,
        "u": rng.standard_normal((i % 7 + 1, 3)),
        "ids": rng.integers(0, 2**40, size=i % 5, dtype=np.int64),
        "mask": rng.integers(0, 2, size=4).astype(bool),
        "f32": rng.standard_normal(8).astype(np.float32),
    }


def _assert_same(got: dict, want: dict) -> None:
    assert got.keys() == want.keys()
    for k, v in want.items():
        if isinstance(v, np.ndarray):
            assert got[k].dtype == v.dtype and got[k].shape == v.shape, k
            np.testing.assert_array_equal(got[k], v, err_msg=k)
        else:
            assert got[k] == v, k


@pytest.mark.integration
def test_ordered_messages_with_arrays_between_two_transports(transports):
    """(a) 200 messages with arrays arrive complete, identical and in order."""
    ep = local_endpoint(free_tcp_port())
    run = _run_id("ordered")
    dem = transports(run, "dem", listen=[ep], subscribe=["corr/x"])
    cnem = transports(run, "cnem", connect=[ep], subscribe=["step/x"])
    dem.wait_for(["cnem"], timeout=STARTUP)
    cnem.wait_for(["dem"], timeout=STARTUP)
    assert {"dem", "cnem"} <= dem.alive()

    rng = np.random.default_rng(0)
    sent = [_arrays(rng, i) for i in range(200)]
    for msg in sent:  # all at once: ordering must hold with many in flight
        dem.publish("step/x", msg)
    for want in sent:
        _assert_same(cnem.recv("step/x", timeout=10), want)
    assert cnem.poll("step/x") is None  # nothing extra

    # The other direction, as a ping-pong.
    for i in range(20):
        cnem.publish("corr/x", {"i": i, "x": np.full(5, float(i))})
        got = dem.recv("corr/x", timeout=10)
        assert got["i"] == i
        np.testing.assert_array_equal(got["x"], np.full(5, float(i)))


@pytest.mark.integration
def test_first_message_after_wait_for_is_not_lost(transports):
    """Topics given as subscribe= are declared before the token: a sender that
    has seen the token may publish at once (pub/sub has no history)."""
    for trial in range(5):
        ep = local_endpoint(free_tcp_port())
        run = _run_id(f"first-{trial}")
        receiver = transports(run, "cnem", listen=[ep], subscribe=["step/x"])
        sender = transports(run, "dem", connect=[ep])
        sender.wait_for(["cnem"], timeout=STARTUP)
        sender.publish("step/x", {"first": trial})
        assert receiver.recv("step/x", timeout=5) == {"first": trial}
        sender.close()
        receiver.close()


@pytest.mark.integration
def test_queued_messages_delivered_before_participant_died(transports):
    """Messages a participant sent before dying are still delivered; then ParticipantDied."""
    ep = local_endpoint(free_tcp_port())
    run = _run_id("last-words")
    iface = transports(run, "interface", listen=[ep], subscribe=["step/x"])
    dem = transports(run, "dem", connect=[ep])
    iface.watch(["dem"])
    dem.wait_for(["interface"], timeout=STARTUP)
    iface.wait_for(["dem"], timeout=STARTUP)
    for i in range(3):
        dem.publish("step/x", {"i": i})
    dem.close()
    deadline = time.monotonic() + 5.0
    while "dem" in iface.alive() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert "dem" not in iface.alive()
    assert [iface.recv("step/x", timeout=5)["i"] for _ in range(3)] == [0, 1, 2]
    with pytest.raises(ParticipantDied) as err:
        iface.recv("step/x", timeout=5)
    assert err.value.role == "dem"
    with pytest.raises(ParticipantDied):
        iface.poll("step/x")
    with pytest.raises(ParticipantDied):
        iface.wait_for(["dem"], timeout=1)


@pytest.mark.integration
def test_connect_before_listen(transports):
    """(b) The connecting side starts 1 s before the listener; messages still flow."""
    ep = local_endpoint(free_tcp_port())
    run = _run_id("late-listener")
    t0 = time.monotonic()
    cnem = transports(run, "cnem", connect=[ep], subscribe=["step/x"])
    time.sleep(1.0)
    dem = transports(run, "dem", listen=[ep], subscribe=["corr/x"])
    dem.wait_for(["cnem"], timeout=STARTUP)
    cnem.wait_for(["dem"], timeout=STARTUP)
    # Retry period is capped at 0.5 s, so the link is up ~0.5 s after the
    # listener at worst; 5 s total leaves room for a slow machine.
    assert time.monotonic() - t0 < 5.0

    for i in range(10):
        dem.publish("step/x", {"i": i, "u": np.arange(i, dtype=np.float64)})
    for i in range(10):
        got = cnem.recv("step/x", timeout=10)
        assert got["i"] == i
        np.testing.assert_array_equal(got["u"], np.arange(i, dtype=np.float64))
    cnem.publish("corr/x", {"ok": True})
    assert dem.recv("corr/x", timeout=10) == {"ok": True}


@pytest.mark.integration
def test_runs_are_isolated_on_shared_endpoints(transports):
    """(c) Two runs in one zenoh mesh (same endpoint) never see each other's messages."""
    ep = local_endpoint(free_tcp_port())
    run1, run2 = _run_id("iso-1"), _run_id("iso-2")
    # All four sessions hang off the same listener.  Zenoh peers do not relay
    # for each other, so run 2's two participants also listen: gossip (via
    # a1) tells them about each other and they link directly - a1 and b1 see
    # all of run 2's traffic pass by their sessions' routing, not their keys.
    a1 = transports(run1, "dem", listen=[ep], subscribe=["step/x"])
    b1 = transports(run1, "cnem", connect=[ep], subscribe=["step/x"])
    a2 = transports(run2, "dem", connect=[ep], listen=[local_endpoint(free_tcp_port())],
                    subscribe=["step/x"])
    b2 = transports(run2, "cnem", connect=[ep], listen=[local_endpoint(free_tcp_port())],
                    subscribe=["step/x"])
    for t, other in ((a1, "cnem"), (b1, "dem"), (a2, "cnem"), (b2, "dem")):
        t.wait_for([other], timeout=STARTUP)

    for i in range(5):
        a2.publish("step/x", {"run": 2, "i": i})
    for i in range(5):
        assert b2.recv("step/x", timeout=10) == {"run": 2, "i": i}
    a1.publish("step/x", {"run": 1, "i": 0})
    assert b1.recv("step/x", timeout=10) == {"run": 1, "i": 0}
    # b1 got run 1's message, sent after all of run 2's had reached b2, and
    # nothing else; run 2 got nothing from run 1; a1 did not get its own
    # message back.  0.3 s of grace for any stray sample to land (loopback
    # delivery takes < 1 ms).
    time.sleep(0.3)
    assert b1.poll("step/x") is None
    assert a1.poll("step/x") is None
    assert b2.poll("step/x") is None and a2.poll("step/x") is None
    # Liveliness is per run too.
    assert a1.alive() == {"dem", "cnem"} and a2.alive() == {"dem", "cnem"}
    b2.close()
    time.sleep(0.3)
    assert a1.alive() == {"dem", "cnem"} and a2.alive() == {"dem"}


@pytest.mark.integration
def test_recv_and_wait_for_timeouts(transports):
    """(d) recv raises TransportTimeout after its timeout (and within +1 s)."""
    ep = local_endpoint(free_tcp_port())
    run = _run_id("timeout")
    t = transports(run, "dem", listen=[ep], subscribe=["corr/x"], timeout=0.5)
    for timeout in (0.05, 0.7):
        t0 = time.monotonic()
        with pytest.raises(TransportTimeout) as err:
            t.recv("corr/x", timeout=timeout)
        took = time.monotonic() - t0
        # Never early; late by at most the waker period (0.1 s) plus
        # scheduling noise, far below the required 1 s.
        assert timeout - 0.01 <= took < timeout + 1.0, took
        assert err.value.topic == "corr/x" and err.value.timeout == timeout
    t0 = time.monotonic()
    with pytest.raises(TransportTimeout):
        t.recv("corr/x")  # default timeout of the Transport: 0.5 s
    assert 0.49 <= time.monotonic() - t0 < 1.5

    t0 = time.monotonic()
    with pytest.raises(TransportTimeout) as err:
        t.wait_for(["dem", "cnem", "interface"], timeout=0.3)
    assert time.monotonic() - t0 < 1.3
    assert err.value.missing == ["cnem", "interface"]
    assert "cnem" in str(err.value) and "interface" in str(err.value)

    assert t.poll("corr/x") is None
    with pytest.raises(TransportError, match="not subscribed"):
        t.recv("never/subscribed", timeout=0.1)
    t.close()
    t.close()  # idempotent
    with pytest.raises(TransportError, match="closed"):
        t.publish("corr/x", {"a": 1})


# The child: a "dem" participant that subscribes, shows its token and sleeps.
_CHILD = textwrap.dedent(
    """
    import sys, time
    from common.transport.session import Transport
    t = Transport(sys.argv[1], "dem", connect=[sys.argv[2]], subscribe=["corr/x"])
    print("ready", flush=True)
    time.sleep(120)
    """
)


@pytest.mark.integration
def test_sigkilled_participant_is_detected(transports):
    """(e) SIGKILL of a child 'dem' makes the parent's recv raise ParticipantDied('dem')."""
    ep = local_endpoint(free_tcp_port())
    run = _run_id("sigkill")
    parent = transports(run, "interface", listen=[ep], subscribe=["step/x"])
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(PROJECT_ROOT), env.get("PYTHONPATH")) if p)
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, run, ep],
        cwd=PROJECT_ROOT, env=env, stdout=subprocess.PIPE, text=True,
    )
    try:
        parent.watch(["dem"])
        parent.wait_for(["dem"], timeout=STARTUP)
        killed_at: list[float] = []

        def kill() -> None:
            killed_at.append(time.monotonic())
            child.send_signal(signal.SIGKILL)

        threading.Timer(0.5, kill).start()  # kill while the parent is blocked in recv
        with pytest.raises(ParticipantDied) as err:
            parent.recv("step/x", timeout=30)
        detected = time.monotonic() - killed_at[0]
    finally:
        child.kill()
        child.wait(timeout=10)
    assert err.value.role == "dem"
    assert child.returncode == -signal.SIGKILL
    # Bound: the kernel closes the killed process's TCP socket, zenoh drops the
    # session on EOF and emits the liveliness DELETE; measured ~3 ms.  Were
    # the FIN lost, the 3 s link lease would still expire the session.  10 s
    # (the requirement) leaves ample margin for a loaded machine.
    assert detected < 10.0, f"ParticipantDied came {detected:.2f} s after SIGKILL"
    assert "dem" not in parent.alive()
    with pytest.raises(ParticipantDied):
        parent.check()  # sticky


def test_free_tcp_port_skips_the_ports_handed_out():
    """The launcher picks its leader's port and then its own: the second pick must not return the
    first (closed again, the OS may hand it out twice; the launcher then held its leader's port)."""
    first = free_tcp_port()
    taken = {first}
    for _ in range(20):
        p = free_tcp_port(exclude=taken)
        assert p not in taken and 0 < p < 65536
        taken.add(p)


def test_free_tcp_port_retries_when_the_os_returns_an_excluded_port(monkeypatch):
    """The OS seldom hands out the same closed port twice, so the test above can pass without the
    exclusion: here the sockets report the excluded port first (as the OS once did in CI), and the
    pick must go on to the next one and close every socket it bound."""
    import types

    from common.transport import session

    reported = iter([40001, 40001, 40002])   # the leader's port twice, then another
    made = []

    class FakeSocket:
        def __init__(self, *args):
            self.port, self.closed = next(reported), False
            made.append(self)

        def bind(self, addr):
            assert addr == ("127.0.0.1", 0)

        def getsockname(self):
            return ("127.0.0.1", self.port)

        def close(self):
            self.closed = True

    fake = types.SimpleNamespace(socket=FakeSocket, AF_INET=session.socket.AF_INET,
                                 SOCK_STREAM=session.socket.SOCK_STREAM)
    monkeypatch.setattr(session, "socket", fake)
    assert session.free_tcp_port(exclude={40001}) == 40002
    assert len(made) == 3 and all(s.closed for s in made)
