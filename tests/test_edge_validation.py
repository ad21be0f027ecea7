"""Every user-supplied number is checked at the edge: fault specs, --set, config ranges, `hpr up` flags.

Truth: the physical ranges themselves — the 10-bit ADC at V_ref 5 V saturates (a bias at the bound
reads full scale, so nothing beyond it can mean more), WGS-84 latitude ±90° and longitude ±180°, a
variance is positive.
"""

from __future__ import annotations

import math
import subprocess
import sys

import pytest

from common import config as cfgmod
from common.config import parse_initial_soc
from services.motion.config import MotionSection
from services.sim.faults import MAX_GPS_ERROR_M, MAX_TIME_S, FaultError, parse_fault
from services.sim.plant import Plant, PlantConfig
from services.sim.sensors import ADC_COUNTS, ADC_VREF
from services.stack.flags import check_up_flags
from tests.conftest import ROOT

BUS_DIVIDER = 6.6  # the bus-voltage divider: 0.2 V at the pin reads 1.32 V (tests/test_sim_plant.py)


@pytest.mark.parametrize("spec,msg", [
    ("sensor_bias:start=0,channel=bus_v,value=1e308", "within ±5 V"),
    ("sensor_bias:start=0,channel=bus_v,value=-5.01", "within ±5 V"),
    ("sensor_bias:start=0,channel=yaw,value=3.2", "within ±3.14159 rad"),
    ("sensor_bias:start=0,channel=gps,value=1e5", "within ±10000 m"),
    ("sensor_bias:start=0,channel=gps,value=inf", "infinite"),
    ("sensor_noise:start=0,channel=load_i,sigma=-0.1", r"in \[0, 5\]"),
    ("sensor_noise:start=0,channel=gps,sigma=1e308", r"in \[0, 10000\]"),
    ("gps_outage:start=1e308", "start=1e\\+308 s must be in"),
    ("gps_outage:start=-1", "must be in"),
    ("gps_outage:start=1,duration=0", "duration=0 s must be in"),
    ("gps_outage:start=1,duration=1e12", "duration=1e\\+12 s must be in"),
    ("pack_resistance:start=1,pack=battery1,factor=1e308", r"factor must be in \(0, 100\]"),
    ("pack_fade:start=1,pack=battery1,factor=nan", "NaN"),
])
def test_out_of_range_fault_parameters_are_one_line_errors(spec, msg):
    with pytest.raises(FaultError, match=msg) as info:
        parse_fault(spec)
    assert "\n" not in str(info.value) and spec in str(info.value)


def test_fault_bounds_are_the_physical_ones_and_the_bound_itself_is_accepted():
    parse_fault(f"sensor_bias:start={MAX_TIME_S:g},duration={MAX_TIME_S:g},channel=bus_v,value={ADC_VREF}")
    parse_fault(f"sensor_bias:start=0,channel=yaw,value={-math.pi}")
    parse_fault(f"sensor_noise:start=0,channel=gps,sigma={MAX_GPS_ERROR_M:g}")
    parse_fault("gps_outage:start=0,duration=inf")
    # A bias of V_ref at the pin already reads full scale: anything larger could not read differently.
    plant = Plant(PlantConfig(sources="battery"), faults=[parse_fault(f"sensor_bias:start=0,channel=bus_v,"
                                                                      f"value={ADC_VREF}")])
    outs = [plant.step(6.0, 6.0) for _ in range(20)]
    full_scale = (ADC_COUNTS - 1) * ADC_VREF / ADC_COUNTS * BUS_DIVIDER
    assert outs[-1].t_s == pytest.approx(20 * plant.cfg.dt_s)  # the simulation advances
    assert outs[-1].sensed_bus_v == pytest.approx(full_scale, rel=0.01)
    assert outs[-1].bus_v < 30.0  # the true bus is a 6-cell pack, far below the saturated reading


@pytest.mark.parametrize("toml,where", [
    ("[gps]\norigin = [91.0, 0.0, 0.0]\n", "gps.origin.0"),
    ("[gps]\norigin = [0.0, -180.5, 0.0]\n", "gps.origin.1"),
    ("[gps]\norigin = [0.0, 0.0, -1e9]\n", "gps.origin.2"),
    ("[gps]\ndevice_enu_origin = [-90.1, 0.0, 0.0]\n", "gps.device_enu_origin.0"),
    ("[motion.kalman]\nq = [1e308, -5.0]\n", "motion.kalman.q.0"),
    ("[motion.kalman]\nq = [0.03, -5.0]\n", "motion.kalman.q.1"),
    ("[motion.kalman]\nr = 0.0\n", "motion.kalman.r"),
    ("[sim.plant]\norigin_lat_deg = 91.0\n", "sim.plant.origin_lat_deg"),
    ("[sim.plant]\nstart_x_m = 1e308\n", "sim.plant.start_x_m"),
    ("[sim.plant.sensors]\ngps_sigma_m = 1e308\n", "sim.plant.sensors.gps_sigma_m"),
    ("[power_manager]\ninitial_socs = {battery1 = 1.5}\n", "power_manager.initial_socs.battery1"),
    ("[sim]\nfaults = [\"sensor_bias:start=0,channel=bus_v,value=1e308\"]\n", "sim.faults"),
])
def test_config_check_refuses_out_of_range_values_in_one_line(tmp_path, toml, where):
    f = tmp_path / "robot.toml"
    f.write_text(toml)
    r = subprocess.run([sys.executable, "-m", "common.cli", "config", "check", str(f)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert str(f) in lines[0] and where in lines[0]


def test_variance_bounds_keep_the_thesis_values():
    section = MotionSection.model_validate({"kalman": {"q": [0.03, 0.03], "r": 0.1}})
    assert section.kalman.q == (0.03, 0.03)  # thesis §5.1


@pytest.mark.parametrize("item,msg", [
    ("nosuch.x=1", "unknown section 'nosuch'"),
    ("motion.nosuch=1", "motion.nosuch: Extra inputs are not permitted"),
    ("motion.kalman.q=[1e308, -5.0]", "motion.kalman.q.0"),
    ("robot.nosuch=1", "robot.nosuch"),
    ("gps.origin=[91.0, 0.0, 0.0]", "gps.origin.0"),
    ("motion=1", "expected section.field=value"),
    (".x=1", "expected section.field=value"),
])
def test_set_must_name_a_known_section_and_field(item, msg):
    with pytest.raises(cfgmod.ConfigError, match=msg) as info:
        cfgmod.load(None, [item])
    assert "\n" not in str(info.value)


def test_set_on_a_known_field_still_works():
    cfg = cfgmod.load(None, ["motion.gpc.lam=3.5", "io_bridge.sim_steps=true", 'robot.id="r7"'])
    assert cfg.robot.id == "r7" and cfg.section("motion", MotionSection).gpc.lam == 3.5


def test_hpr_run_refuses_an_unknown_set_before_starting():
    r = subprocess.run([sys.executable, "-m", "common.cli", "run", "power_manager", "--set", "nosuch.x=1"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "unknown section 'nosuch'" in lines[0]


@pytest.mark.parametrize("flags,msg", [
    (dict(duration_s=-1.0), "--duration -1"),
    (dict(duration_s=math.nan), "--duration nan"),
    (dict(duration_s=1e308), "--duration 1e\\+308"),
    (dict(wall_timeout_s=0.0), "--wall-timeout 0"),
    (dict(speed="1e9"), "--speed '1e9'"),
    (dict(speed="nan"), "--speed 'nan'"),
    (dict(speed="fast"), "--speed 'fast'"),
    (dict(initial_soc=["battery1=1.5"]), r"SOC must be in \[0, 1\]"),
    (dict(initial_soc=["battery1=nan"]), r"SOC must be in \[0, 1\]"),
    (dict(initial_soc=["battery3=0.5"]), "expected battery1=SOC or battery2=SOC"),
    (dict(faults=["sensor_bias:start=0,channel=bus_v,value=1e308"]), "within ±5 V"),
    (dict(robot="a/b"), "--robot 'a/b'"),
    (dict(seed=-1), "--seed -1"),
])
def test_hpr_up_flags_are_checked_before_anything_starts(flags, msg):
    args = dict(duration_s=None, wall_timeout_s=None, speed="max", initial_soc=[], faults=[], robot="r1", seed=1)
    with pytest.raises(ValueError, match=msg) as info:
        check_up_flags(**{**args, **flags})
    assert "\n" not in str(info.value)


def test_hpr_up_with_a_bad_flag_exits_2_in_one_line():
    r = subprocess.run([sys.executable, "-m", "common.cli", "up", "--sim", "--initial-soc", "battery1=7"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and lines == ["hpr up: error: --initial-soc 'battery1=7': SOC must be in [0, 1]"]
    assert parse_initial_soc("battery2=0.25") == ("battery2", 0.25)
