"""Authentication and access control over real Zenoh (mutual TLS identities, common/security.py).

The topology is the one `hpr up --sim` builds: the operator's session is a router holding the
plain-TCP observer rendezvous and the TLS rendezvous; each service is a TLS peer with its own
certificate. Every positive case (the operator, the owner) runs beside the negative one, so a
test that passes because nothing is delivered at all is impossible.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
import zenoh

from common import bus, keys, security
from common import messages as m
from tests.conftest import free_port, plain_client, wait_until
from tests.power_helpers import sample as power_sample

ROBOT = "sa1"


@pytest.fixture(scope="module")
def creds(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("creds") / "credentials"
    security.provision(out, days=security.CERT_DAYS_THROWAWAY)
    return out


class Mesh:
    """An operator router and service peers with their own identities, plus anonymous observers."""

    def __init__(self, creds: Path, tmp: Path) -> None:
        self.observer = f"tcp/127.0.0.1:{free_port()}"
        self.secure = f"tls/127.0.0.1:{free_port()}"
        self.file = security.write_config(tmp / "zenoh.json5", security.secure_config(
            creds, [self.secure, "tls/127.0.0.1:0"], [self.secure]))
        self.sessions: list[zenoh.Session] = []
        router = security.secure_config(creds, [self.secure], [], observer=self.observer, mode="router")
        self.operator_file = security.write_config(tmp / "router.json5", router)
        self.router = self.open(security.OPERATOR, self.operator_file)

    def open(self, identity: str, path: Path | None = None) -> zenoh.Session:
        s = bus.open_session(path or self.file, identity=identity)
        self.sessions.append(s)
        return s

    def anonymous_peer(self) -> zenoh.Session:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", json.dumps([self.observer]))
        conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        s = zenoh.open(conf)
        self.sessions.append(s)
        return s

    def anonymous_client(self) -> zenoh.Session:
        s = plain_client(self.observer)
        self.sessions.append(s)
        return s

    def close(self) -> None:
        TOKENS.clear()
        for s in reversed(self.sessions):
            s.close()


@pytest.fixture
def mesh(creds, tmp_path):
    mh = Mesh(creds, tmp_path)
    yield mh
    mh.close()


def collect(session: zenoh.Session, key: str) -> list[bytes]:
    got: list[bytes] = []
    session.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
    return got


TOKENS: list[zenoh.LivelinessToken] = []  # a token lives as long as its Python object


def wait_alive(observer: zenoh.Session, session: zenoh.Session, name: str) -> None:
    """Declare a health token on ``session`` and wait until ``observer`` sees it (routes are up)."""
    TOKENS.append(session.liveliness().declare_token(keys.health_token(ROBOT, name)))
    assert bus.wait_for_liveliness(observer, keys.health_token(ROBOT, name), 15), f"{name} never linked"


def relay_cmd(closed: bool) -> bytes:
    return bus.encode(m.RelayCommand(stamp=1, seq=0, battery1=closed, battery2=False, supercap=False,
                                     fuel_cell=False, reason="test"))


@pytest.mark.parametrize("topic", [keys.RELAY_CMD, keys.MOTOR_CMD, keys.MISSION])
def test_unauthenticated_client_commands_nothing_operator_does(mesh, topic):
    sim = mesh.open("sim")
    wait_alive(mesh.router, sim, "sim")
    got = collect(sim, topic.key(ROBOT))
    anon_c, anon_p = mesh.anonymous_client(), mesh.anonymous_peer()
    assert bus.wait_for_liveliness(anon_c, keys.health_token(ROBOT, "sim"), 15)  # linked: sees the stack
    assert bus.wait_for_liveliness(anon_p, keys.health_token(ROBOT, "sim"), 15)
    time.sleep(0.5)  # the subscriber's declaration reaches every session
    for s in (anon_c, anon_p):
        for _ in range(20):
            s.put(topic.key(ROBOT), b"anonymous")
    mesh.router.put(topic.key(ROBOT), b"operator")
    assert wait_until(lambda: b"operator" in got, 10), "the operator's command was not delivered"
    time.sleep(0.3)
    assert got == [b"operator"], got


def test_a_service_cannot_write_another_services_command_key(mesh):
    sim = mesh.open("sim")
    motion = mesh.open("motion")
    pm = mesh.open("power_manager")
    for name, s in (("sim", sim), ("motion", motion), ("power_manager", pm)):
        wait_alive(mesh.router, s, name)
    relays = collect(sim, keys.RELAY_CMD.key(ROBOT))
    motor = collect(sim, keys.MOTOR_CMD.key(ROBOT))
    power = collect(pm, keys.POWER.key(ROBOT))
    time.sleep(1.0)  # gossip links the peers directly and the subscriptions propagate
    motion.put(keys.RELAY_CMD.key(ROBOT), b"motion")     # not motion's key
    pm.put(keys.MOTOR_CMD.key(ROBOT), b"power_manager")  # not power_manager's key
    motion.put(keys.POWER.key(ROBOT), b"motion")         # a forged sensor sample
    pm.put(keys.RELAY_CMD.key(ROBOT), b"power_manager")  # its own
    motion.put(keys.MOTOR_CMD.key(ROBOT), b"motion")     # its own
    sim.put(keys.POWER.key(ROBOT), b"sim")               # its own
    assert wait_until(lambda: relays and motor and power, 10), (relays, motor, power)
    time.sleep(0.3)
    assert (relays, motor, power) == ([b"power_manager"], [b"motion"], [b"sim"])


def test_power_manager_query_answers_the_operator_only(mesh):
    pm = mesh.open("power_manager")
    calls: list[bytes] = []

    def on_query(q: zenoh.Query) -> None:
        calls.append(q.payload.to_bytes() if q.payload else b"")
        q.reply(q.key_expr, b'{"ok": true}')
    pm.declare_queryable(keys.query_key(ROBOT, "power_manager", "cmd"), on_query)
    wait_alive(mesh.router, pm, "power_manager")
    anon = mesh.anonymous_client()
    assert bus.wait_for_liveliness(anon, keys.health_token(ROBOT, "power_manager"), 15)
    reset = json.dumps({"op": "reset-soc", "pack": "battery2", "soc": 0.0}).encode()
    anon_replies = [r for r in anon.get(keys.query_key(ROBOT, "power_manager", "cmd"), payload=reset, timeout=2.0)]
    assert not any(r.ok is not None for r in anon_replies) and calls == []
    # an impostor queryable (anonymous or another service) is never asked in the operator's place
    motion = mesh.open("motion")
    wait_alive(mesh.router, motion, "motion")
    motion.declare_queryable(keys.query_key(ROBOT, "power_manager", "cmd"), lambda q: q.reply(q.key_expr, b"forged"))
    time.sleep(0.5)
    replies = [r.ok.payload.to_bytes() for r in mesh.router.get(keys.query_key(ROBOT, "power_manager", "cmd"),
                                                                  payload=b'{"op": "status"}', timeout=5.0)
               if r.ok is not None]
    assert replies == [b'{"ok": true}'] and calls == [b'{"op": "status"}']


def test_viewer_queries_the_commands_and_writes_nothing_else(mesh):
    """Least privilege of the ``viewer`` identity: its queries reach the power manager and the collapse reset,
    while its puts on command keys and its queries of anything else are dropped (motion beside it: refused)."""
    pm, cd, sim = mesh.open("power_manager"), mesh.open("collapse_detector"), mesh.open("sim")
    calls: list[str] = []
    for s, q in ((pm, keys.POWER_CMD), (cd, keys.COLLAPSE_RESET)):
        s.declare_queryable(q.key(ROBOT), lambda qy: (calls.append(str(qy.key_expr)),
                                                      qy.reply(qy.key_expr, b'{"ok": true}')))
    for name, s in (("power_manager", pm), ("collapse_detector", cd), ("sim", sim)):
        wait_alive(mesh.router, s, name)
    viewer, motion = mesh.open("viewer"), mesh.open("motion")
    wait_alive(mesh.router, viewer, "viewer")
    wait_alive(mesh.router, motion, "motion")
    relays = collect(sim, keys.RELAY_CMD.key(ROBOT))
    time.sleep(1.0)  # gossip links the peers directly and the subscriptions propagate
    for q in (keys.POWER_CMD, keys.COLLAPSE_RESET):
        got = [r.ok.payload.to_bytes() for r in viewer.get(q.key(ROBOT), payload=b"{}", timeout=5.0) if r.ok]
        assert got == [b'{"ok": true}'], q.suffix
        assert not [r for r in motion.get(q.key(ROBOT), payload=b"{}", timeout=1.0) if r.ok], q.suffix
    assert calls == [keys.POWER_CMD.key(ROBOT), keys.COLLAPSE_RESET.key(ROBOT)]
    viewer.put(keys.RELAY_CMD.key(ROBOT), b"viewer")  # not the viewer's key
    pm.put(keys.RELAY_CMD.key(ROBOT), b"power_manager")
    assert wait_until(lambda: relays, 10)
    time.sleep(0.3)
    assert relays == [b"power_manager"]


def test_unauthenticated_observer_sees_telemetry(mesh):
    sim = mesh.open("sim")
    wait_alive(mesh.router, sim, "sim")
    anon_c, anon_p = mesh.anonymous_client(), mesh.anonymous_peer()
    got_c, got_p = collect(anon_c, keys.everything(ROBOT)), collect(anon_p, keys.everything(ROBOT))
    assert bus.wait_for_liveliness(anon_p, keys.health_token(ROBOT, "sim"), 15)
    pub = bus.Bus(sim, ROBOT).publisher(keys.POWER)
    sample = power_sample(time.time_ns() / 1e6, b1=(24.0, 1.0))
    stop = threading.Event()

    def publish() -> None:
        while not stop.is_set():
            pub.put(sample.model_copy())
            time.sleep(0.02)
    t = threading.Thread(target=publish)
    t.start()
    try:
        assert wait_until(lambda: got_c and got_p, 10), (len(got_c), len(got_p))
    finally:
        stop.set()
        t.join()
    assert m.PowerSample.model_validate_json(got_c[-1]).battery1.voltage == 24.0


def test_foreign_credentials_command_nothing(mesh, tmp_path):
    """Another CA's operator (another robot's, or a throwaway set) is not this robot's operator."""
    other = tmp_path / "other"
    security.provision(other, identities=(security.OPERATOR,), days=1)
    sim = mesh.open("sim")
    wait_alive(mesh.router, sim, "sim")
    got = collect(sim, keys.RELAY_CMD.key(ROBOT))
    conf = security.secure_config(other, ["tls/127.0.0.1:0"], [mesh.secure])
    foreign = mesh.open(security.OPERATOR, security.write_config(tmp_path / "foreign.json5", conf))
    time.sleep(1.0)
    assert not foreign.info.peers_zid() and not foreign.info.routers_zid(), "TLS accepted a foreign CA"
    foreign.put(keys.RELAY_CMD.key(ROBOT), b"foreign")
    mesh.router.put(keys.RELAY_CMD.key(ROBOT), b"operator")
    assert wait_until(lambda: b"operator" in got, 10)
    assert got == [b"operator"]


def test_missing_credentials_are_a_one_line_startup_error(creds, tmp_path):
    conf = security.secure_config(creds, ["tls/127.0.0.1:0"], [])
    path = security.write_config(tmp_path / "z.json5", conf)
    with pytest.raises(security.CredentialError, match=r"no-such-service\.pem: no such file") as e:
        bus.load_config(path, identity="no-such-service")
    assert "\n" not in str(e.value)
    # ACL without TLS identities is refused rather than opened with every username anonymous
    plain = dict(conf)
    plain.pop("transport")
    with pytest.raises(security.CredentialError, match="access_control needs"):
        bus.load_config(security.write_config(tmp_path / "p.json5", plain))
    # a private key others can read is refused
    loose = tmp_path / "loose"
    security.provision(loose, identities=("motion",), days=1)
    (loose / "motion-key.pem").chmod(0o644)
    with pytest.raises(security.CredentialError, match="chmod 600"):
        bus.load_config(security.write_config(tmp_path / "l.json5", security.secure_config(loose, [], [])),
                        identity="motion")


def test_provisioned_files_and_permissions(creds):
    assert (creds.stat().st_mode & 0o777) == 0o700
    for ident in security.IDENTITIES:
        cert, key = security.identity_files(creds, ident)
        assert cert.is_file() and (key.stat().st_mode & 0o777) == 0o600
    assert not list(creds.glob("ca-key*")), "the CA key must not be kept"


def test_a_group_certificate_acts_as_its_members_and_as_nobody_else(tmp_path):
    """The simulator's `lockstep` group (services together in one process): its one certificate may
    publish each member's keys, and is refused on another service's, as that service's own peers are."""
    creds = tmp_path / "credentials"
    security.provision(creds, identities=(*security.IDENTITIES, *security.GROUPS), days=security.CERT_DAYS_THROWAWAY)
    secure = f"tls/127.0.0.1:{free_port()}"
    groups = security.GROUPS
    services = security.write_config(tmp_path / "zenoh.json5", security.secure_config(
        creds, [secure, "tls/127.0.0.1:0"], [secure], groups=groups))
    router_file = security.write_config(tmp_path / "router.json5", security.secure_config(
        creds, [secure], [], mode="router", groups=groups))
    sessions = [bus.open_session(router_file, identity=security.OPERATOR)]
    try:
        receiver = bus.open_session(services, identity="recorder")  # any peer: it checks what it receives
        group = bus.open_session(services, identity="lockstep")
        sessions += [receiver, group]
        wait_alive(sessions[0], receiver, "recorder")
        wait_alive(sessions[0], group, "motion")  # a member's health token: allowed
        own = [keys.MOTOR_CMD.key(ROBOT), keys.RELAY_CMD.key(ROBOT), keys.POWER.key(ROBOT),
               keys.DIAGNOSTICS.key(ROBOT, service="collapse_detector")]
        foreign = [keys.DIAGNOSTICS.key(ROBOT, service="recorder"), keys.DIAGNOSTICS.key(ROBOT, service="gps")]
        got = {k: collect(receiver, k) for k in own + foreign}
        time.sleep(1.0)  # gossip links the peers directly and the subscriptions propagate
        for k in foreign + own:
            group.put(k, b"group")
        assert wait_until(lambda: all(got[k] for k in own), 10), {k: v for k, v in got.items() if not v}
        time.sleep(0.3)
        assert {k: got[k] for k in foreign} == {k: [] for k in foreign}
    finally:
        TOKENS.clear()
        for s in reversed(sessions):
            s.close()
