"""Collapse detector: features vs numpy's FFT, data windows vs the batch API, Algorithm 1, traces, CLI, model."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from models.battery import discharge_batch
from services.collapse_detector.data import generate
from services.collapse_detector.detect import PackMonitor, alarm_class, detect_trace
from services.collapse_detector.features import FeatureExtractor, FeatureSettings, trace_windows
from services.collapse_detector.model import DEFAULT_MODEL, load_model
from services.collapse_detector.profiles import Profile, sampled_currents
from services.collapse_detector.traces import TraceError, read_csv
from tests.conftest import ROOT


def test_thesis_feature_is_matlab_zero_padded_fft_bin() -> None:
    """2|Y(0.78125 Hz)|/N == bin 2 of fft(y, 2^nextpow2(200)) with MATLAB's single-sided scaling."""
    rng = np.random.default_rng(3)
    y = 22.0 + 0.3 * rng.standard_normal((5, 200)) + np.linspace(0, -0.5, 200)
    ref = 2.0 * np.abs(np.fft.fft(y, 256, axis=1)[:, 2]) / 200
    np.testing.assert_allclose(FeatureExtractor(FeatureSettings())(y)[:, 0], ref, rtol=1e-12)
    # a constant window leaks through the Dirichlet kernel: 2|sin(Nω/2)/sin(ω/2)|/N · V
    w = 2 * np.pi * 0.78125 * 0.01
    gain = 2 * abs(np.sin(200 * w / 2) / np.sin(w / 2)) / 200
    assert FeatureExtractor(FeatureSettings())(np.full((1, 200), 22.0))[0, 0] == pytest.approx(22.0 * gain)


def test_interval_averaged_currents_conserve_charge() -> None:
    """Fast waves average to I/2 per sample; every wave's charge equals the closed-form integral."""
    prof = [Profile("sine", 4.0, 1000.0), Profile("square", 4.0, 100.0), Profile("triangle", 6.0, 0.1),
            Profile("square", 2.0, 0.01)]
    i = sampled_currents(prof, 0, 10_000)
    np.testing.assert_allclose(i[0], 2.0, atol=1e-9)
    np.testing.assert_allclose(i[1], 2.0, atol=1e-9)
    assert i[2].sum() * 0.01 == pytest.approx(6.0 / 2 * 100.0, rel=1e-9)  # 10 full periods at mean I/2
    t = np.arange(10_000) * 0.01
    np.testing.assert_allclose(i[3], np.where((t % 100.0) < 50.0, 2.0, 0.0), atol=1e-9)  # slow wave: pointwise
    assert (i >= 0).all() and (i <= 6.0 + 1e-12).all()


def test_generated_windows_match_the_recorded_discharge() -> None:
    """Streaming windows during the batch run == windows cut from the recorded traces afterwards."""
    prof = [Profile("constant", 10.0), Profile("square", 10.0, 0.1)]
    ds = generate(prof)
    i = sampled_currents(prof, 0, 800_000)
    rec = discharge_batch(i, 0.01)
    s = FeatureSettings(kind="rich")
    ext = FeatureExtractor(s)
    for j in range(2):
        v = rec.voltages[j]
        wins = trace_windows(v, s)
        feats = ext(wins, trace_windows(i[j, : len(v)], s))
        mine = ds.features[ds.profile == j]
        assert len(mine) == len(wins) == (len(v) - 200) // 199 + 1
        np.testing.assert_allclose(mine, feats, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ds.soc[ds.profile == j], rec.socs[j][np.arange(len(wins)) * 199 + 199])
    # the collapse target is exactly SOC ≤ 10 % at the window's last sample
    assert ((ds.target[:, 0] == 1) == (ds.soc <= 0.10)).all()
    assert 0.03 < ds.target[:, 0].mean() < 0.12
    assert ds.digest() == generate(prof, workers=2).digest()


def _trace(current: float, seconds: float):
    n = int(seconds / 0.01)
    res = discharge_batch(np.full((1, n), current), 0.01)
    v = res.voltages[0]
    return np.arange(1, len(v) + 1) * 0.01, v, np.full(len(v), current), res.socs[0]


@pytest.mark.slow
def test_streaming_monitor_equals_offline_detection() -> None:
    det = load_model()
    t, v, i, _ = _trace(10.0, 2500.0)
    off = detect_trace(det, t, v, i)
    mon = PackMonitor(det)
    first_ann = first_vt = first_ct = None
    outs = []
    for k in range(len(v)):
        r = mon.add(v[k], i[k], 0.01)
        first_vt = k if first_vt is None and mon.vt_alarm else first_vt
        first_ct = k if first_ct is None and mon.ct_alarm else first_ct
        if r is not None:
            outs.append(r.output1)
            if first_ann is None and r.alarm:
                first_ann = k
    np.testing.assert_allclose(outs, off.outputs[:, 0], rtol=1e-12)
    assert (first_ann, first_vt, first_ct) == (off.ann_alarm_index, off.vt_alarm_index, off.ct_alarm_index)
    assert off.ct_alarm_t == pytest.approx(0.9 * 6.6 * 3600 / 10.0, abs=0.02)  # Coulomb counting at 10 A
    mon.reset()
    assert not (mon.alarm or mon.vt_alarm or mon.ct_alarm) and mon.soc_cc == 1.0


def test_alarm_classes() -> None:
    assert [alarm_class(s) for s in (0.5, 0.1, 0.085, 0.07, 0.069, None)] == ["FA", "TA", "TA", "TA", "LA", "LA"]


@pytest.mark.slow
def test_shipped_model_meets_the_thesis_and_reproduces() -> None:
    """The shipped model's recorded split MSE beats the thesis (0.045); a reduced exact retrain reproduces."""
    from services.collapse_detector.train import reduced_reproduction

    det = load_model()
    meta = det.meta
    assert meta["metrics"]["val_mse"] <= 0.045 and meta["metrics"]["test_accuracy"] >= 0.934
    assert len(meta["data"]["sha256"]) == 64 and meta["seed"] == meta["training"]["seed"]
    rep = meta["reproduction"]
    again = reduced_reproduction(det.settings, meta["training"]["hidden"], meta["training"]["optimizer"],
                                 meta["seed"], augment_seed=meta["data"].get("augment_seed"),
                                 iterations=meta["training"]["iterations"])
    assert again["data_sha256"] == rep["data_sha256"]
    np.testing.assert_allclose(again["probe_outputs"], rep["probe_outputs"], atol=2e-4)
    assert again["val_mse"] == pytest.approx(rep["val_mse"], abs=1e-5)


def test_csv_errors_name_file_and_line(tmp_path) -> None:
    cases = {
        "missing.csv": ("t,voltage\n0,24\n", ":1: missing column(s) current"),
        "nonnum.csv": ("t,voltage,current\n0,24,1\n0.01,abc,1\n", ":3: non-numeric"),
        "back.csv": ("t,voltage,current\n0,24,1\n0.01,24,1\n0.005,24,1\n", ":4: time not increasing"),
        "rate.csv": ("t,voltage,current\n0,24,1\n0.1,24,1\n", ":3: sample interval 0.1 s"),
    }
    for name, (text, expect) in cases.items():
        p = tmp_path / name
        p.write_text(text)
        with pytest.raises(TraceError) as exc:
            read_csv(p)
        assert str(exc.value).startswith(str(p)) and expect in str(exc.value) and "\n" not in str(exc.value)


def _write_csv(path, t, v, i) -> None:
    with open(path, "w") as fh:
        fh.write("t,voltage,current\n")
        for row in zip(t, v, i, strict=True):
            fh.write(f"{row[0]:.2f},{row[1]:.5f},{row[2]:.4f}\n")


@pytest.mark.slow
def test_detect_cli_many_files_and_mcap(tmp_path) -> None:
    from mcap.writer import Writer

    from common.messages import PowerSample, SourceReading

    t, v, i, soc = _trace(10.0, 2400.0)
    good = tmp_path / "good.csv"
    _write_csv(good, t - t[0], v, i)
    bad = tmp_path / "bad.csv"
    bad.write_text("t,volts,current\n0,1,2\n")
    rec = tmp_path / "rec.mcap"
    with open(rec, "wb") as fh:
        w = Writer(fh)
        w.start()
        ch = w.register_channel(topic="hpr/r1/io/power", message_encoding="json", schema_id=0)
        zero = SourceReading(voltage=0.0, current=0.0)
        first = (len(v) - 199 * 200) // 199 * 199  # the last ~200 windows, aligned with the CSV windows
        for k in range(first, len(v)):
            msg = PowerSample(stamp=int(round(t[k] * 1e9)), seq=k, bus_v=v[k], load_a=i[k], battery1=zero,
                              battery2=SourceReading(voltage=v[k], current=i[k]), supercap=zero, fuel_cell=zero)
            w.add_message(ch, log_time=msg.stamp, publish_time=msg.stamp, data=msg.model_dump_json().encode())
        w.finish()
    unfinished = tmp_path / "cut.mcap"
    unfinished.write_bytes(rec.read_bytes()[: rec.stat().st_size * 3 // 4])
    proc = subprocess.run([sys.executable, "-m", "common.cli", "collapse", "detect", str(good), str(bad), str(rec),
                           str(unfinished), "--pack", "battery2", "--json"], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr  # one exit code for errors across commands
    lines = [json.loads(x) for x in proc.stdout.splitlines()]
    assert [x["file"] for x in lines] == [str(good), str(rec), str(unfinished)]
    err = [x for x in proc.stderr.splitlines() if "bad.csv" in x]
    assert len(err) == 1 and "bad.csv:1: missing column(s) voltage" in err[0]
    assert err[0].startswith("hpr collapse detect: error: ")
    det = load_model(DEFAULT_MODEL)
    ref = detect_trace(det, t - t[0], v, i)
    assert lines[0]["ann"]["alarm_t"] == pytest.approx(ref.ann_alarm_t)
    assert lines[0]["ct"]["alarm_t"] == pytest.approx(ref.ct_alarm_t, abs=0.011)
    assert lines[0]["kf"]["alarm_t"] == pytest.approx(ref.kf_alarm_t)
    # the recording holds only the last ~200 windows: the robust features start with no history there,
    # so its alarm may come a few windows later than in the full trace, never earlier than the knee
    assert 0.0 <= lines[1]["ann"]["alarm_t"] - (lines[0]["ann"]["alarm_t"] + t[0]) <= 10 * 1.99
    assert lines[1]["vt"]["alarm_t"] <= lines[1]["ann"]["alarm_t"]
    # the alarm falls in the knee: the true SOC at the ANN alarm is below the stable region
    k = int(round(lines[0]["ann"]["alarm_t"] / 0.01))
    assert 0.07 <= soc[k] <= 0.10
    assert lines[2]["ann"]["output_max"] <= lines[1]["ann"]["output_max"]


def test_shipped_models_are_package_data() -> None:
    """models/ is a package, and pyproject's package-data ships its .pt and .json files."""
    import tomllib

    pkg = ROOT / "services" / "collapse_detector" / "models"
    assert (pkg / "__init__.py").exists()
    patterns = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["*"]
    assert "*.pt" in patterns and "*.json" in patterns
    for name in ("default", "thesis"):
        assert (pkg / f"{name}.pt").stat().st_size < 100_000 and (pkg / f"{name}.json").exists()
