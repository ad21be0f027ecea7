import subprocess
import sys

import pytest
from pydantic import Field

from common import config as cfgmod
from tests.conftest import ROOT


class MotionLike(cfgmod.StrictModel):
    lam: float = Field(default=1.0, gt=0)


def test_defaults_without_file():
    cfg = cfgmod.load(None)
    assert cfg.robot.id == "r1" and cfg.bus.rendezvous == "tcp/127.0.0.1:7447"


def test_bad_value_one_line(tmp_path):
    f = tmp_path / "robot.toml"
    f.write_text('[robot]\nid = "r1"\n[motion]\nlam = -1\n')
    cfg = cfgmod.load(f)
    with pytest.raises(cfgmod.ConfigError) as exc:
        cfg.section("motion", MotionLike)
    text = str(exc.value)
    assert "\n" not in text and str(f) in text and "motion.lam" in text and "greater than 0" in text


def test_bad_toml_and_bad_common_section(tmp_path):
    f = tmp_path / "robot.toml"
    f.write_text("[robot\n")
    with pytest.raises(cfgmod.ConfigError, match="invalid TOML"):
        cfgmod.load(f)
    f.write_text('[bus]\nclock = "sundial"\n')
    with pytest.raises(cfgmod.ConfigError, match=r"bus\.clock"):
        cfgmod.load(f)


def test_overrides():
    cfg = cfgmod.load(None, ["motion.lam=3.5", 'robot.id="r7"'], section_model=lambda name: MotionLike)
    assert cfg.robot.id == "r7"
    assert cfg.section("motion", MotionLike).lam == 3.5


def test_cli_config_check(tmp_path):
    good = subprocess.run([sys.executable, "-m", "common.cli", "config", "check", str(ROOT / "deploy/robot.toml")],
                          cwd=ROOT, capture_output=True, text=True)
    assert good.returncode == 0, good.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text('[robot]\nid = "has space"\n')
    r = subprocess.run([sys.executable, "-m", "common.cli", "config", "check", str(bad)], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and str(bad) in lines[0] and "robot.id" in lines[0]


def test_cli_version_and_unknown_service():
    r = subprocess.run([sys.executable, "-m", "common.cli", "--version"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("hpr ")
    r = subprocess.run([sys.executable, "-m", "common.cli", "run", "nosuch"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and "unknown service 'nosuch'" in r.stderr and len(r.stderr.strip().splitlines()) == 1
