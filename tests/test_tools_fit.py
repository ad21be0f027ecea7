"""The CLI tools fit together: one trace format from `hpr sim discharge` into `hpr collapse detect`, and
`hpr collapse train`'s defaults are the recipes of the shipped models."""

from __future__ import annotations

import csv
import gzip
import json

import numpy as np
import pytest
from mcap.reader import make_reader

from common.cli import build_parser, main
from common.traces import COLUMNS, SAMPLE_PERIOD_S, TraceWriter, time_decimals
from services.collapse_detector.traces import TraceError, read_csv
from tests.conftest import ROOT

MODELS = ROOT / "services" / "collapse_detector" / "models"


def test_discharge_trace_pipes_into_detect_and_the_ann_alarms_in_the_knee(tmp_path, capsys) -> None:
    """A drive-like square load from 15 % SOC to cutoff, written gzip at the default rate (every 10 ms step),
    read by `hpr collapse detect` as it is: the ANN alarms where the true SOC (the trace's own column) is in
    the thesis's true-alarm band, 10 % down to 7 % (thesis §4.1)."""
    out = tmp_path / "trace.csv.gz"
    assert main(["sim", "discharge", "--load", "square:6.6,0.5", "--soc", "0.15", "--csv", str(out)]) == 0
    capsys.readouterr()
    with gzip.open(out, "rt", newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == [*COLUMNS, "soc"]
    a = np.asarray(rows[1:], dtype=float)
    np.testing.assert_allclose(np.diff(a[:, 0]), SAMPLE_PERIOD_S, atol=1e-9)  # 100 Hz, what the detector needs
    assert a[-1, 1] <= 18.0 + 1e-6  # ran to the pack cutoff (Table 4: 18 V)
    assert main(["collapse", "detect", str(out), "--initial-soc", "0.15", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    t_alarm = res["ann"]["alarm_t"]
    assert t_alarm is not None
    soc_at_alarm = a[np.searchsorted(a[:, 0], t_alarm - 1e-9), 3]
    assert 0.07 <= soc_at_alarm <= 0.10, soc_at_alarm
    # the detector read the very samples: its CT baseline (Coulomb counting from 15 %) alarms where the
    # trace's own charge integral reaches 10 %
    q = 0.15 - np.cumsum(a[:, 2] * SAMPLE_PERIOD_S) / (3600.0 * 6.6)
    assert res["ct"]["alarm_t"] == pytest.approx(a[np.argmax(q <= 0.10), 0], abs=0.011)


def test_trace_writer_and_reader_agree_plain_and_gzip(tmp_path) -> None:
    t = np.arange(300) * SAMPLE_PERIOD_S + 12345.0  # hours into a discharge: the times stay exact
    v = 24.0 - 0.001 * np.arange(300)
    i = 2.0 + np.sin(np.arange(300))
    for name in ("a.csv", "a.csv.gz"):
        with TraceWriter(tmp_path / name, SAMPLE_PERIOD_S, extra=("soc",)) as w:
            for row in zip(t, v, i, np.zeros(300), strict=True):
                w.add(*row)
        rt, rv, ri = read_csv(tmp_path / name)
        np.testing.assert_allclose(rt, t, atol=1e-9)
        np.testing.assert_allclose(rv, v, atol=1e-6)
        np.testing.assert_allclose(ri, i, atol=1e-6)
    assert time_decimals(0.01) == 2 and time_decimals(0.005) == 3 and time_decimals(1.0) == 0
    (tmp_path / "junk.csv.gz").write_bytes(b"not gzip at all")
    with pytest.raises(TraceError, match="junk.csv.gz"):
        read_csv(tmp_path / "junk.csv.gz")


def test_discharge_csv_period_must_be_a_multiple_of_the_step(tmp_path, capsys) -> None:
    out = tmp_path / "x.csv"
    assert main(["sim", "discharge", "--load", "constant:6.6", "--csv", str(out), "--csv-period", "0.015"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--csv-period 0.015" in err[0] and not out.exists()


def _train_args(*argv: str):
    from services.collapse_detector.cli import train_recipe

    args = build_parser().parse_args(["collapse", "train", *argv])
    return args, train_recipe(args)


@pytest.mark.parametrize(("argv", "model"), [((), "default"), (("--features", "thesis"), "thesis"),
                                             (("--features", "rich"), "rich")])
def test_train_defaults_are_the_shipped_models_recipes(argv, model) -> None:
    """`hpr collapse train` with no options trains what models/default.json records (feature set, collapse
    SOC, network size, optimiser and steps, seed, augmentation, field cases); likewise each feature set."""
    from services.collapse_detector.profiles import thesis_grid
    from services.collapse_detector.train import recipe_iterations

    meta = json.loads((MODELS / f"{model}.json").read_text())
    args, r = _train_args(*argv)
    assert args.features == meta["features"]["kind"]
    assert r.collapse_soc == pytest.approx(meta["features"]["collapse_soc"])
    tr = meta["training"]
    assert (r.hidden, r.optimizer, r.seed, recipe_iterations(r)) == (tr["hidden"], tr["optimizer"], tr["seed"],
                                                                      tr["iterations"])
    # an older file has no augment_seed: it was trained before the option existed (none)
    assert r.seed == meta["seed"] and r.augment_seed == meta["data"].get("augment_seed")
    if args.features == "robust":  # the grid plus the field cases, as the recipe line says
        assert meta["data"]["profiles"] == len(thesis_grid()) + r.field_cases
        assert f"plus {r.field_cases} field loads" in meta["data"]["recipe"]


def test_train_options_override_and_table8_keeps_the_thesis_feature(capsys) -> None:
    args, r = _train_args("--hidden", "12", "--iterations", "50")
    assert (args.features, r.hidden, r.iterations, r.optimizer) == ("robust", 12, 50, "adam")
    args, _ = _train_args("--table8")
    assert args.features == "thesis"
    assert main(["collapse", "train", "--optimizer", "newton"]) == 2
    assert "--optimizer 'newton'" in capsys.readouterr().err


def test_a_trace_is_also_a_load(tmp_path) -> None:
    """`--load csv:TRACE` takes a trace's current column by name (not the voltage beside it)."""
    from services.sim.loads import parse_load

    with TraceWriter(tmp_path / "tr.csv.gz", 1.0) as w:
        for k, amps in enumerate((4.0, 8.0, 4.0)):
            w.add(float(k), 24.0, amps)
    prof = parse_load(f"csv:{tmp_path / 'tr.csv.gz'}")
    np.testing.assert_allclose(prof.samples(4, 0.5), [4.0, 4.0, 8.0, 8.0])


def test_report_picks_the_missions_robot_not_the_recorders(rendezvous, tmp_path) -> None:
    """A recorder started on its own (robot id r1, its own diagnostics and events under hpr/r1/recorder/…)
    records a mission driven by robot r7: `hpr report` with no --robot reports r7's mission."""
    from common import bus, keys
    from services.recorder.replay import publish_on_zenoh
    from tests.conftest import spawn, stop, wait_matched, wait_until
    from tests.recorder_mission import Truth, mission

    out = tmp_path / "run.mcap"
    proc = spawn(["-m", "common.cli", "record", str(out), "--rendezvous", rendezvous])
    s = bus.open_session(None, rendezvous)
    try:
        assert bus.wait_for_liveliness(s, keys.health_token("r1", "recorder"), 20), "recorder never came up"
        publish, close = publish_on_zenoh(s)
        assert wait_matched(s, keys.MOTION_STATE.key("r7")), "the recorder's subscription never reached us"
        truth = Truth()
        sent = 0
        for key, msg in mission(duration_s=3.0, robot="r7", t0_ns=10**9, truth=truth):
            publish(key, bus.encode(msg), "application/json;" + type(msg).__name__)
            sent += 1
        diags: list = []
        b = bus.Bus(s, "r1")
        b.subscribe(keys.DIAGNOSTICS, lambda msg, _k: diags.append(msg), service="recorder")
        # every mission message is in the file once the recorder's own count of written ones passes it
        assert wait_until(lambda: bool(diags) and diags[-1].counters.get("written", 0) >= sent, 30)
        close()
        b.close()
    finally:
        s.close()
        stop(proc, 10)
    with open(out, "rb") as fh:
        robots = {c.topic.split("/")[1] for c in make_reader(fh).get_summary().channels.values()
                  if c.topic.startswith("hpr/")}
    assert robots == {"r1", "r7"}  # the recorder's own keys and the mission's
    report = tmp_path / "report"
    assert main(["report", str(out), "--out", str(report)]) == 0
    summary = json.loads((report / "summary.json").read_text())
    assert summary["robot"] == "r7"
    assert summary["distance_m"] == pytest.approx(truth.distance_m, rel=1e-3)
    assert summary["energy_wh"]["battery1"] == pytest.approx(truth.energy_wh["battery1"], rel=0.01)


def test_gps_decode_without_json_is_a_readable_summary(tmp_path, capsys) -> None:
    """Counts per message type, the origin, first and last fix with the time between them, and positions as
    lat/lon/h and ENU that agree with pymap3d (an independent geodesy library)."""
    import pymap3d

    from services.gps import midg

    origin = (25.31, 55.49, 0.0)
    cap = bytearray(b"\x00\x81\xa1junk")
    pts = []
    for k in range(50):
        lat, lon, h = 25.31 + k * 1e-5, 55.49 - k * 2e-5, 3.0
        if k % 10 == 0:
            cap += midg.encode_gps_pv(1000 + k * 20, midg.Position("LLA", lon, lat, h))
            pts.append((lat, lon, h))
        cap += midg.encode_nav_pv(1000 + k * 20, midg.Position("ECEF", *pymap3d.geodetic2ecef(lat, lon, h)))
        pts.append((lat, lon, h))
        cap += midg.encode_nav_sensor(1000 + k * 20, 45.0)
    f = tmp_path / "capture.bin"
    f.write_bytes(bytes(cap))
    assert main(["gps", "decode", str(f), "--origin", "25.31,55.49,0"]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    lines = out.splitlines()
    assert lines[1] == "messages: GPS_PV 5, NAV_PV 50, NAV_SENSOR 50"
    assert lines[2] == "positions: 55 (55 valid)"
    assert "(--origin)" in lines[3]
    assert lines[4].startswith("first fix: GPS time 1.000 s") and lines[5].startswith("last fix: GPS time 1.980 s")
    assert lines[6] == "duration: 0.980 s between the first and last fix"
    e, n, u = pymap3d.geodetic2enu(*pts[-1], *origin)
    assert f"E {e:.2f} N {n:.2f} U {u:.2f} m" in lines[5]
    table = lines[lines.index("") + 2:]
    rows = [r.split() for r in table if r and r[0] != "("]
    assert 10 <= len(rows) <= 21 and rows[-1][0] == "0.980"  # spread over the capture, the last one included
    for r in rows:
        lat, lon, h, e_, n_, u_ = map(float, r[2:8])
        assert (lat, lon, h) in [pytest.approx(p, abs=1e-6) for p in pts]
        assert (e_, n_, u_) == pytest.approx(pymap3d.geodetic2enu(lat, lon, h, *origin), abs=0.02)


def test_duration_longer_than_the_mission_repeats_it(tmp_path) -> None:
    """`hpr up --duration` past the mission's end drives it again: laps × ⌈duration / mission time⌉, the
    mission time being the path length at the cruise speed (the robot is never faster)."""
    import math

    from common.runner import ServiceError
    from services.motion import mission as missions
    from services.stack.laps import extend_for_duration, mission_seconds

    short = ROOT / "tests" / "data" / "mission_short.json"
    m = missions.load(short)
    t = mission_seconds(m)
    seg = np.hypot(*np.diff(m.waypoints, axis=0).T)
    assert t == pytest.approx(seg.sum() * m.laps / m.speed_m_s)
    assert extend_for_duration(str(short), 0.9 * t, tmp_path) is None  # the mission covers it: unchanged
    assert extend_for_duration(str(short), None, tmp_path) is None
    ext = extend_for_duration(str(short), 100.0, tmp_path)
    assert ext is not None and ext.laps == m.laps * math.ceil(100.0 / t)
    longer = missions.load(ext.path)
    assert longer.laps == ext.laps and np.array_equal(longer.waypoints, m.waypoints)
    assert mission_seconds(longer) >= 100.0 and "--duration 100 s drives it" in ext.note
    default = extend_for_duration(None, 420.0, tmp_path)  # the package's loop (≈ 189 s) three times
    assert default is not None and default.laps == 3
    (tmp_path / "bad.json").write_text('{"waypoints": [[0, 0]]}')
    with pytest.raises(ServiceError, match="--mission: .*bad.json"):
        extend_for_duration(str(tmp_path / "bad.json"), 60.0, tmp_path)
