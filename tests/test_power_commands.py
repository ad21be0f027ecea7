"""power_manager's operator commands (the queryable's request/response JSON), without a bus."""

from __future__ import annotations

import json

from common.messages import PowerState
from services.power_manager import commands
from services.power_manager.config import PowerManagerConfig
from services.power_manager.manager import PowerManager
from services.power_manager.switchover import Command
from tests.power_helpers import relays, sample

B1, SC = "battery1", "supercap"


def started() -> PowerManager:
    mgr = PowerManager(PowerManagerConfig(initial_soc=1.0, min_dwell_s=0.0))
    mgr.start(0)
    mgr.on_relays(relays(5, {B1}))
    mgr.on_power(sample(10, b1=(23.0, 2.0)))
    return mgr


def test_requests_from_json_or_query_parameters():
    assert commands.parse_request(b'{"op": "status"}', "") == {"op": "status"}
    assert commands.parse_request(b"", "op=reset-soc;pack=battery2;soc=0.5") == {
        "op": "reset-soc", "pack": "battery2", "soc": 0.5}


def test_status_reply_holds_a_valid_power_state():
    out = commands.handle(started(), b'{"op": "status"}', "", 20_000_000, state_file="/x/pm.json",
                          counters={"commands": 3})
    assert out.reply["ok"] and not out.refused and out.actions == []
    assert out.reply["state_file"] == "/x/pm.json" and out.reply["counters"] == {"commands": 3}
    assert out.reply["status"]["configuration"] == "battery" and out.reply["status"]["active_pack"] == B1
    PowerState.model_validate(out.reply["state"])  # the same model as power/state
    json.dumps(out.reply)  # what goes on the wire


def test_set_sources_commands_the_new_pattern():
    out = commands.handle(started(), b'{"op": "set-sources", "configuration": "battery+sc"}', "", 20_000_000)
    assert out.reply["ok"] and out.reply["configuration"] == "battery+sc"
    assert out.reply["target"] == {"battery1": True, "battery2": False, "supercap": True, "fuel_cell": False}
    assert [a.pattern.closed for a in out.actions if isinstance(a, Command)] == [frozenset({B1, SC})]


def test_reset_soc_sets_the_pack():
    mgr = started()
    out = commands.handle(mgr, b"", "op=reset-soc;pack=battery1;soc=0.25", 20_000_000)
    assert out.reply == {"ok": True, "pack": B1, "soc": 0.25} and out.op == "reset-soc"
    assert mgr.packs[B1].soc == 0.25


def test_bad_requests_are_one_line_refusals():
    mgr = started()
    cases = {
        b"[1, 2]": "request must be a JSON object",
        b'{"op": "reboot"}': "unknown op 'reboot' (status, set-sources, reset-soc)",
        b'{"op": "set-sources"}': "set-sources needs a string 'configuration'",
        b'{"op": "reset-soc", "pack": "battery1", "soc": true}': "reset-soc needs 'pack'",
        b'{"op": "reset-soc", "pack": "battery3", "soc": 0.5}': "unknown pack 'battery3'",
        b'{"op": "set-sources", "configuration": "nuclear"}': "nuclear",
        b"{not json": "Expecting property name",
    }
    for payload, why in cases.items():
        out = commands.handle(mgr, payload, "", 20_000_000)
        assert out.refused and out.reply["ok"] is False and out.actions == [], payload
        assert why in out.reply["error"] and "\n" not in out.reply["error"], (payload, out.reply)
    assert mgr.packs[B1].soc == 1.0 and mgr.configuration == "battery"  # nothing changed
