"""The deployment's pieces on their own: the graph's command lines, the systemd unit template,
the mutual-TLS flags of every service, and `irisnav status` reading a graph."""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from irisnav.graph import load_graph
from irisnav.status import expected_services
from services.common.bus import TlsFiles, add_bus_args, tls_from_args, zenoh_config
from services.common.errors import BadInput
from tests.netns import GRAPH, ROOT

UNIT = ROOT / "deploy" / "systemd" / "irisnav@.service"


def _deploy(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "irisnav.deploy", *args], capture_output=True, text=True, timeout=60)


def test_the_graph_gives_each_service_its_machine_config_identity_and_router() -> None:
    r = _deploy("show", str(GRAPH), "--tls-dir", "/srv/tls")
    assert r.returncode == 0, r.stderr
    lines = {ln.split(" -m ")[1].split()[0]: ln.split() for ln in r.stdout.splitlines() if not ln.startswith("#")}
    assert set(lines) == {"services.capture", "irisnav", "services.detect", "services.fit", "services.pose",
                          "services.recorder", "services.arm"}
    arm = lines["services.arm"]
    assert arm[arm.index("--tls-cert") + 1] == "/srv/tls/arm.crt" and arm[arm.index("--name") + 1] == "arm"
    assert arm[arm.index("--connect") + 1] == "tls/vision-pc:7447"
    assert arm[arm.index("--zenoh-config") + 1].endswith("deploy/zenoh/robot-pc.json5")
    assert arm[arm.index("--lease-ms") + 1] == "1000"
    router = lines["irisnav"]
    assert "--connect" not in router and router[router.index("--zenoh-config") + 1].endswith("zenoh/router.json5")
    detect = lines["services.detect"]
    assert detect[detect.index("--connect") + 1] == "tls/localhost:7447", "the vision PC dials its own router"
    assert _deploy("services", str(GRAPH), "--machine", "robot-pc").stdout.split() == ["arm"]
    assert _deploy("services", str(GRAPH), "--machine", "vision-pc").stdout.split() == [
        "router", "detect", "fit", "pose", "recorder"]


def test_bad_graphs_are_one_clear_line(tmp_path: Path) -> None:
    bad = tmp_path / "g.toml"
    bad.write_text('router = "tls/x:7447"\n[[machine]]\nname = "a"\nzenoh_config = "z.json5"\nnmae = "typo"\n')
    r = _deploy("show", str(bad))
    assert r.returncode == 2 and "nmae" in r.stderr and str(bad) in r.stderr and "Traceback" not in r.stderr
    r = _deploy("exec", str(GRAPH), "nosuch")
    assert r.returncode == 2 and "'nosuch' is not in the graph" in r.stderr
    r = _deploy("services", str(GRAPH), "--machine", "laptop")
    assert r.returncode == 2 and "laptop" in r.stderr
    noroute = tmp_path / "n.toml"
    noroute.write_text('router = "tls/x:7447"\n[[machine]]\nname = "a"\nzenoh_config = "z.json5"\n'
                       '[[machine.service]]\nname = "arm"\nargs = ["-m", "services.arm"]\n')
    with pytest.raises(BadInput, match="exactly one service must be the router"):
        load_graph(noroute)


def test_the_systemd_template_verifies_and_restarts_on_failure_after_the_network(tmp_path: Path) -> None:
    text = UNIT.read_text()
    for line in ("Restart=on-failure", "After=network-online.target", "Wants=network-online.target",
                 "ExecStart=/opt/irisnav/.venv/bin/python -m irisnav.deploy exec /etc/irisnav/or.toml %i",
                 "StartLimitIntervalSec=0"):
        assert line in text.splitlines(), line
    assert shutil.which("systemd-analyze"), "systemd-analyze (systemd) checks the unit file"
    unit = tmp_path / "irisnav@.service"
    unit.write_text(text.replace("/opt/irisnav/.venv/bin/python", sys.executable))
    r = subprocess.run(["systemd-analyze", "verify", str(tmp_path / "irisnav@arm.service")], capture_output=True,
                       text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 0 and not r.stderr.strip(), r.stderr


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_bus_args(p)
    return p.parse_args(list(argv))


def test_tls_flags_set_mutual_tls_for_both_directions_and_name_missing_files(tmp_path: Path) -> None:
    for name in ("ca.crt", "me.crt", "me.key"):
        (tmp_path / name).write_text("pem")
    files = tls_from_args(_args("--tls-ca", str(tmp_path / "ca.crt"), "--tls-cert", str(tmp_path / "me.crt"),
                                "--tls-key", str(tmp_path / "me.key")))
    assert files == TlsFiles(str(tmp_path / "ca.crt"), str(tmp_path / "me.crt"), str(tmp_path / "me.key"))
    conf = zenoh_config("client", ["tls/h:7447"], None, str(ROOT / "deploy" / "zenoh" / "robot-pc.json5"), tls=files)
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["connect_certificate"] == str(tmp_path / "me.crt")
    assert tls["listen_private_key"] == str(tmp_path / "me.key") and tls["root_ca_certificate"] == str(
        tmp_path / "ca.crt")
    assert tls["verify_name_on_connect"] is True, "the file's other TLS settings stay"
    assert tls_from_args(_args()) is None
    with pytest.raises(BadInput, match="missing --tls-key"):
        tls_from_args(_args("--tls-ca", "a", "--tls-cert", "b"))
    with pytest.raises(BadInput, match=f"--tls-cert file {tmp_path}/nope.crt does not exist"):
        zenoh_config(tls=TlsFiles(str(tmp_path / "ca.crt"), str(tmp_path / "nope.crt"), str(tmp_path / "me.key")))


def test_status_expects_the_services_of_either_kind_of_graph() -> None:
    def expect(graph: Path) -> list[str]:
        return expected_services(argparse.Namespace(expect=["operator-console"], graph=str(graph)))

    assert expect(GRAPH) == ["operator-console", "capture", "router", "detect", "fit", "pose", "recorder", "arm"]
    assert expect(ROOT / "deploy" / "local.toml") == ["operator-console", "router", "detect", "fit", "pose", "arm",
                                                      "recorder", "capture"]
    assert expect(ROOT / "deploy" / "openloop.toml") == ["operator-console", "router", "detect", "fit", "pose",
                                                         "recorder", "capture"]
