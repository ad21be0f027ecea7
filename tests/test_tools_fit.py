"""The CLI tools fit together: one trace format from `hpr sim discharge` into `hpr collapse detect`, and
`hpr collapse train`'s defaults are the recipes of the shipped models."""

from __future__ import annotations

import csv
import gzip
import json

import numpy as np
import pytest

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
