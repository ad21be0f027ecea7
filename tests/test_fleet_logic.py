"""The fleet's pure parts (common/fleet.py, common/fleet_credentials.py, services/fleet/sim.py :func:`plan`)."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import NameOID

from common import fleet, fleet_credentials, security
from services.fleet import sim


def _policy_rules(acl: dict, cn: str) -> list[dict]:
    subjects = {s["id"] for s in acl["subjects"] if cn in s.get("cert_common_names", [])}
    ids = {r for p in acl["policies"] if set(p["subjects"]) & subjects for r in p["rules"]}
    return [r for r in acl["rules"] if r["id"] in ids]


def test_robot_rules_are_scoped_to_the_robot_and_its_identities():
    acl = fleet.robot_access_control("r2", security.GROUPS)
    motion = _policy_rules(acl, "r2.motion")
    assert motion and all(e.startswith("hpr/r2/") for r in motion for e in r["key_exprs"])
    assert _policy_rules(acl, "motion") == []  # a bare service name (another robot's set) is nobody here
    assert _policy_rules(acl, "r1.motion") == []
    assert _policy_rules(acl, "r2.lockstep")  # the simulator's group, scoped too
    ops = {tuple(s["cert_common_names"]) for s in acl["subjects"] if s["id"] == security.OPERATOR}
    assert ops == {("operator", "r2.operator")}  # the ground's operator and the robot's own


def test_ground_rules_let_a_robot_write_only_its_keys_and_query_nothing():
    acl = fleet.ground_access_control(["r1", "r2"])
    r1 = _policy_rules(acl, "r1.operator")
    assert [e for r in r1 for e in r["key_exprs"]] == ["hpr/r1/**"]
    assert all("query" not in r["messages"] for r in r1)
    assert _policy_rules(acl, fleet.OBSERVER) == []  # only what anyone may: observe
    viewer = _policy_rules(acl, "viewer")  # the live view at the ground: the commands, token-checked in the viewer
    assert [e for r in viewer for e in r["key_exprs"]] == ["hpr/*/power_manager/cmd", "hpr/*/collapse_detector/reset"]
    anyone = [r for r in acl["rules"] if r["id"] in ("observe", "fleet-status")]
    assert {m for r in anyone for m in r["messages"]} <= {*security.READ, "query"}
    assert next(r for r in anyone if r["id"] == "fleet-status")["key_exprs"] == ["hprfleet/**"]
    assert acl["default_permission"] == "deny"


def test_downsampling_has_one_rule_per_concrete_key_on_egress():
    ds = fleet.downsampling("r3", {"io/power": 2.0, "gps/fix": 1.0})
    assert ds[0]["flows"] == ["egress"] and ds[0]["messages"] == ["put"]
    assert ds[0]["rules"] == [{"key_expr": "hpr/r3/gps/fix", "freq": 1.0}, {"key_expr": "hpr/r3/io/power", "freq": 2.0}]
    assert fleet.downsampling("r3", {}) == []
    # events, alarms, diagnostics and commands are never in the defaults
    assert not [k for k in fleet.DEFAULT_RATES if k.endswith(("events", "diagnostics", "relay_cmd"))
                or k.startswith("collapse")]


def test_gateway_config_links_local_and_ground_with_a_short_lease(tmp_path):
    link = fleet.LinkSettings(robot="r1", credentials=str(tmp_path), ground=["tls/10.77.1.1:7450"])
    c = fleet.gateway_config(link, "tls/127.0.0.1:4000")
    assert c["mode"] == "router" and c["connect"]["endpoints"] == ["tls/127.0.0.1:4000", "tls/10.77.1.1:7450"]
    assert c["transport"]["link"]["tx"]["lease"] == 1000 and c["connect"]["retry"]["period_max_ms"] == 500
    assert c["transport"]["link"]["tls"]["enable_mtls"] is True


def test_link_settings_errors_are_one_line(tmp_path):
    bad = tmp_path / "link.json"
    bad.write_text(json.dumps({"robot": "r1", "credentials": "x", "ground": [], "lease_ms": 5}))
    with pytest.raises(ValueError) as exc:
        fleet.LinkSettings.load(bad)
    assert "\n" not in str(exc.value) and str(bad) in str(exc.value)
    with pytest.raises(ValueError, match="no such file|No such file"):
        fleet.LinkSettings.load(tmp_path / "absent.json")


def _beat(robot: str, seq: int = 0) -> fleet.Beat:
    return fleet.Beat(robot=robot, seq=seq, sent_ns=0)


def test_table_marks_lost_after_silence_and_back_at_the_next_beat():
    t = fleet.FleetTable(lost_after_s=1.5)
    assert [x.state for x in t.on_beat(_beat("r1"), 100.0)] == ["seen"]
    assert t.tick(101.4) == []
    lost = t.tick(101.6)
    assert [(x.robot, x.state) for x in lost] == [("r1", "lost")] and lost[0].silent_s == pytest.approx(1.6)
    assert t.tick(105.0) == []  # once
    back = t.on_beat(_beat("r1", 1), 131.0)
    assert [x.state for x in back] == ["back"] and back[0].silent_s == pytest.approx(31.0)
    row = t.rows(132.0)[0]
    assert row["link"] == "up" and row["losses"] == 1 and row["for_s"] == 1.0


def test_event_log_merges_a_gap_without_duplicates(tmp_path):
    log = fleet.EventLog(tmp_path / "log.jsonl")
    e1, e2 = b'{"stamp": 1, "kind": "a"}', b'{"stamp": 2, "kind": "b"}'
    assert log.add("r3", "hpr/r3/power/events", e1, "live")
    ring = fleet.EventRing(10)
    ring.add("hpr/r3/power/events", e1)
    ring.add("hpr/r3/power/events", e2)
    assert log.merge("r3", ring.as_json()) == 1  # e1 was already there
    assert log.merge("r3", ring.as_json()) == 0
    assert log.merge("r3", b"not json") == 0
    log.close()
    lines = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [(x["via"], x["event"]["kind"]) for x in lines] == [("live", "a"), ("recovered", "b")]


def test_event_ring_is_bounded():
    ring = fleet.EventRing(3)
    for i in range(5):
        ring.add("k", str(i).encode())
    assert [x["payload"] for x in json.loads(ring.as_json())] == ["2", "3", "4"] and ring.total == 5


def _cn(path: Path) -> str:
    cert = x509.load_pem_x509_certificate(path.read_bytes())
    return str(cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)


def test_fleet_provisioning_one_more_robot_is_one_call(tmp_path):
    d = tmp_path / "fleet"
    fleet_credentials.provision_ground(d, ("10.77.1.1",))
    fleet_credentials.provision_robot(d, "r1", ["tls/10.77.1.1:7450"])
    ca = (d / "ca.pem").read_bytes()
    fleet_credentials.provision_robot(d, "r2", ["tls/10.77.1.1:7450"])  # later: the same CA signs it
    assert (d / "ca.pem").read_bytes() == ca == (d / "robots" / "r2" / "ca.pem").read_bytes()
    assert _cn(d / "robots" / "r2" / "motion.pem") == "r2.motion"
    assert _cn(d / "robots" / "r1" / "operator.pem") == "r1.operator"
    assert _cn(d / "ground" / "operator.pem") == "operator" and _cn(d / "ground" / "observer.pem") == "observer"
    assert stat.S_IMODE((d / "ca-key.pem").stat().st_mode) == 0o600
    assert not (d / "robots" / "r2" / "ca-key.pem").exists()  # a robot never holds the fleet CA's key
    assert fleet_credentials.robots(d) == ["r1", "r2"]
    link = fleet.LinkSettings.load(d / "robots" / "r2" / "link.json")
    assert link.robot == "r2" and link.ground == ["tls/10.77.1.1:7450"] and link.rates_hz == fleet.DEFAULT_RATES
    with pytest.raises(security.CredentialError, match="already holds credentials"):
        fleet_credentials.provision_robot(d, "r2", ["tls/10.77.1.1:7450"])


def test_sim_plan_namespaced_and_loopback(tmp_path):
    p = sim.plan(tmp_path, 3, True, tag="abc123")
    assert p.ground_netns == "hpf-abc123-g" and [r.netns for r in p.robots] == [f"hpf-abc123-r{k}" for k in (1, 2, 3)]
    assert sim.ground_endpoint(p, p.robots[1]) == "tls/10.77.2.1:7450"
    cmds = sim.netns_commands(p)
    assert ["ip", "netns", "add", "hpf-abc123-r3"] in cmds
    assert sim.link_command(p, "r3", "down") == ["ip", "-n", "hpf-abc123-g", "link", "set", "fl-r3", "down"]
    lo = sim.plan(tmp_path, 2, False)
    assert lo.ground_netns is None and sim.netns_commands(lo) == []
    assert len({r.rendezvous for r in lo.robots}) == 2
    with pytest.raises(ValueError, match="loopback"):
        sim.link_command(lo, "r1", "down")
    with pytest.raises(ValueError, match="between 1 and 250"):
        sim.plan(tmp_path, 0, True)
    with pytest.raises(ValueError, match="not in this fleet"):
        p.robot("r9")


def test_status_table_formats_missing_values():
    t = fleet.FleetTable()
    t.on_beat(fleet.Beat(robot="r1", seq=0, sent_ns=0, configuration="battery+fc", active_pack="battery1",
                         soc={"battery1": 0.5, "battery2": None}, progress=0.25), 0.0)
    out = fleet.format_table(t.rows(0.0))
    assert "battery+fc" in out and "50%/–" in out and "25%" in out


def test_fleet_layout_is_in_step_with_its_generator():
    from services.fleet import layout

    committed = (Path(__file__).resolve().parents[1] / "deploy" / "foxglove" / "fleet.json").read_text()
    regenerate = "python -m services.fleet.layout > deploy/foxglove/fleet.json"
    assert committed == layout.render(["r1", "r2", "r3"]), regenerate
    assert "foxglove/hpr/r3/gps/fix" in committed and "hpr/r2/power/state.battery1.soc" in committed


def test_bad_fleet_input_is_one_line(tmp_path, capsys):
    from common.cli import main

    assert main(["fleet", "status", "--fleet-dir", str(tmp_path / "none"), "--json"]) == 2
    assert main(["security", "provision", "--fleet", str(tmp_path / "f"), "--robot", "r1"]) == 2
    assert main(["security", "provision", "--robot", "r1"]) == 2
    assert main(["fleet", "link", "r9", "down", "--fleet-dir", str(tmp_path / "none")]) == 2
    assert main(["up", "--sim", "--fleet", str(tmp_path / "absent.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 5 and all(line.startswith(("hpr fleet", "hpr security", "hpr up")) for line in err), err
