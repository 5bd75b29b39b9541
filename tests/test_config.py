"""The daemon's config file and flags: the shipped example parses to what it says, and every
kind of mistake stops `parkagent run` with one line naming the file (exit status 2)."""

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from agent.car.config import AgentConfig, load_config, parse_config
from agent.cli.run import apply_flags
from agent.model.errors import InputError

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "systemd" / "parkagent.toml.example"
PILOT = REPO / "replay_logs" / "pilot"


def test_shipped_example_parses_to_its_documented_values():
    cfg = load_config(EXAMPLE)
    assert cfg.vehicle_file == EXAMPLE.parent / "vehicle.toml"  # relative to the file
    assert cfg.map_file == EXAMPLE.parent / "map.geojson"
    assert cfg.state_dir is None  # dir = "": $STATE_DIRECTORY
    assert (cfg.can_interface, cfg.can_channel, cfg.can_bitrate) == ("socketcan", "can0", 500000)
    assert (cfg.gps_source, cfg.gps_device, cfg.gps_baud) == ("serial", "/dev/ttyUSB0", 9600)
    assert (cfg.gpsd_host, cfg.gpsd_port) == ("127.0.0.1", 2947)
    assert cfg.sinks["spool"] is True and cfg.sinks["udp"] == ["udp://239.255.0.1:5005?ttl=1"]
    assert cfg.where == str(EXAMPLE)


def test_absolute_paths_and_gps_loss():
    cfg = parse_config(
        {"vehicle": {"file": "/etc/v.toml"}, "state": {"dir": "/var/x"}, "gps": {"loss_s": 2}},
        "/etc/parkagent/agent.toml",
    )
    assert cfg.vehicle_file == Path("/etc/v.toml")
    assert cfg.state_dir == Path("/var/x")
    assert cfg.gps_loss_s == 2.0 and isinstance(cfg.gps_loss_s, float)
    assert cfg.key_file is None


def test_key_file_relative_to_the_config_and_a_key_file_without_our_id(tmp_path):
    from agent.cli.run import message_signer
    from agent.model.auth import add_key, verify

    cfg = parse_config({"auth": {"key_file": "key.toml"}}, tmp_path / "agent.toml")
    assert cfg.key_file == tmp_path / "key.toml"
    key = add_key(cfg.key_file, "probe-07")
    sign = message_signer(cfg.key_file, "probe-07")
    assert verify(sign({"vehicle_id": "probe-07", "seq": 1}), key)
    with pytest.raises(InputError, match="no key for vehicle 'probe-08'") as e:
        message_signer(cfg.key_file, "probe-08")
    assert str(cfg.key_file) in str(e.value)


@pytest.mark.parametrize(
    "doc, words",
    [
        ({"radar": {}}, ["unknown section", "[radar]"]),
        ({"gps": {"devcie": "/dev/ttyUSB0"}}, ["[gps] unknown key", "devcie"]),
        ({"gps": {"baud": "9600"}}, ["[gps] baud must be int", "str"]),
        ({"gps": {"baud": True}}, ["[gps] baud must be int"]),
        ({"gps": {"baud": 0}}, ["[gps] baud must be a positive integer"]),
        ({"gps": {"source": "usb"}}, ["source must be serial, gpsd or none"]),
        ({"gps": {"port": 70000}}, ["port must be a port number"]),
        ({"gps": {"loss_s": -1}}, ["loss_s must be a positive number"]),
        ({"can": {"channel": ""}}, ["[can] channel"]),
        ({"can": {"bitrate": 500.5}}, ["[can] bitrate must be int"]),
        ({"can": "can0"}, ["can must be a table"]),
        ({"sinks": []}, ["sinks must be a table"]),
    ],
)
def test_mistakes_name_the_file_and_the_key(doc, words):
    with pytest.raises(InputError) as e:
        parse_config(doc, "/etc/parkagent/agent.toml")
    text = str(e.value)
    assert text.startswith("/etc/parkagent/agent.toml: ")
    for w in words:
        assert w in text


def test_unreadable_files(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        load_config(tmp_path / "none.toml")
    with pytest.raises(InputError, match="is a directory"):
        load_config(tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_text("[gps\nbaud = 9600\n")
    with pytest.raises(InputError, match="not valid TOML"):
        load_config(bad)


def _flags(**kw) -> argparse.Namespace:
    """`parkagent run`'s own defaults (from its parser, so a new flag is never missing
    here), with ``kw`` on top."""
    from agent.cli import run as run_cmd

    parser = argparse.ArgumentParser()
    run_cmd.add_parser(parser.add_subparsers())
    args = parser.parse_args(["run"])
    for k, v in kw.items():
        assert hasattr(args, k), k
        setattr(args, k, v)
    return args


def test_flags_override_the_file():
    cfg = parse_config({"sinks": {"udp": "udp://127.0.0.1:5005"}}, "/x/agent.toml")
    cfg = apply_flags(
        cfg,
        _flags(channel="vcan0", gps_device="/dev/pts/3", baud=115200, gps_loss=1.5,
               udp=["udp://127.0.0.1:6006"], no_spool=True),
    )  # fmt: skip
    assert cfg.can_channel == "vcan0"
    assert (cfg.gps_source, cfg.gps_device, cfg.gps_baud) == ("serial", "/dev/pts/3", 115200)
    assert cfg.gps_loss_s == 1.5
    assert cfg.sinks["udp"] == ["udp://127.0.0.1:5005", "udp://127.0.0.1:6006"]
    assert cfg.sinks["spool"] is False
    cfg = apply_flags(AgentConfig(), _flags(gpsd="[::1]:2947"))
    assert (cfg.gps_source, cfg.gpsd_host, cfg.gpsd_port) == ("gpsd", "::1", 2947)
    for bad in (_flags(gpsd="localhost"), _flags(baud=-5), _flags(gps_loss=0.0)):
        with pytest.raises(InputError):
            apply_flags(AgentConfig(), bad)


def run_cli(*argv: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "agent", "run", *argv],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
    )


def _one_line_exit_2(r: subprocess.CompletedProcess, *words: str) -> None:
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("parkagent: ")
    assert "Traceback" not in r.stderr
    for w in words:
        assert w in lines[0]


def test_cli_bad_config_is_one_line_and_exit_2(tmp_path):
    cfg = tmp_path / "agent.toml"
    cfg.write_text('[gps]\nbaud = "fast"\n')
    _one_line_exit_2(run_cli("--config", str(cfg)), str(cfg), "[gps] baud")
    cfg.write_text("[can]\nchanel = 'can0'\n")
    _one_line_exit_2(run_cli("--config", str(cfg)), "unknown key", "chanel")
    _one_line_exit_2(run_cli("--config", str(tmp_path / "missing.toml")), "no such file")


def test_cli_bad_vehicle_map_or_sink_is_one_line_and_exit_2(tmp_path):
    state = str(tmp_path / "state")
    common = ("--no-gps", "--channel", "vcan-none", "--state-dir", state)
    _one_line_exit_2(run_cli("--vehicle", str(tmp_path / "v.toml"), *common), "v.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[vehicle]\nid = \n")
    _one_line_exit_2(run_cli("--vehicle", str(broken), *common), "broken.toml")
    vehicle = str(PILOT / "vehicle.toml")
    _one_line_exit_2(
        run_cli("--vehicle", vehicle, "--map", str(tmp_path / "m.geojson"), *common), "m.geojson"
    )
    _one_line_exit_2(
        run_cli("--vehicle", vehicle, "--udp", "udp://example.com:5005", *common),
        "numeric IP address",
    )
    _one_line_exit_2(run_cli(*common), "no vehicle file")
