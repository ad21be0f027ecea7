import json
import math

import pytest
from pydantic import ValidationError

from common import keys
from common import messages as m
from tests.examples import examples


def test_every_model_has_an_example_and_a_topic():
    assert {type(x) for x in examples()} == set(m.ALL_MODELS)
    assert {t.model for t in keys.ALL_TOPICS} == set(m.ALL_MODELS)


@pytest.mark.parametrize("msg", examples(), ids=lambda x: type(x).__name__)
def test_round_trip_and_schema(msg):
    raw = msg.model_dump_json()
    assert type(msg).model_validate_json(raw) == msg
    schema = m.json_schema(type(msg))
    assert schema["title"] == type(msg).__name__
    assert {"stamp", "seq"} <= set(schema["properties"])
    assert "additionalProperties" in schema and schema["additionalProperties"] is False


@pytest.mark.parametrize("msg", examples(), ids=lambda x: type(x).__name__)
def test_unknown_field_rejected(msg):
    data = json.loads(msg.model_dump_json())
    data["bogus"] = 1
    with pytest.raises(ValidationError):
        type(msg).model_validate(data)


def test_nan_and_inf_rejected():
    good = examples()[0].model_dump()
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValidationError):
            m.WheelSpeeds.model_validate({**good, "left_rad_s": bad})
    with pytest.raises(ValidationError):
        m.WheelSpeeds.model_validate_json(json.dumps({**good, "left_rad_s": "NaN"}))


def test_out_of_range_rejected():
    ss = m.SourceState(present=True, connected=True, voltage=24, current=1, soc=0.5).model_dump()
    with pytest.raises(ValidationError):
        m.SourceState.model_validate({**ss, "soc": 1.01})
    with pytest.raises(ValidationError):
        m.SourceState.model_validate({**ss, "soc": -0.01})
    fix = next(x for x in examples() if isinstance(x, m.GpsFix)).model_dump()
    with pytest.raises(ValidationError):
        m.GpsFix.model_validate({**fix, "satellites": -1})
    with pytest.raises(ValidationError):
        m.GpsFix.model_validate({**fix, "lat_deg": 91.0})
    with pytest.raises(ValidationError):
        m.MotorCommand(stamp=-1, seq=0, left_v=0, right_v=0)


def test_keys_layout():
    assert keys.WHEELS.key("r1") == "hpr/r1/io/wheels"
    assert keys.COLLAPSE.key("r1", pack="battery2") == "hpr/r1/collapse/battery2"
    assert keys.COLLAPSE.pattern("r1") == "hpr/r1/collapse/*"
    assert keys.DIAGNOSTICS.key("r1", service="motion") == "hpr/r1/motion/diagnostics"
    assert keys.topic_for_key("hpr/r9/collapse/battery1") is keys.COLLAPSE
    assert keys.topic_for_key("hpr/r9/nope/x") is None
    with pytest.raises(ValueError):
        keys.WHEELS.key("r 1")


def test_bus_docs_up_to_date():
    from common.docs import render
    from tests.conftest import ROOT

    assert (ROOT / "docs" / "bus.md").read_text() == render(), "regenerate: python -m common.docs > docs/bus.md"
