"""Graph files (irisnav.graph): one schema for both layouts, read by one TOML loader whose errors name the file,
the line or the key."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from irisnav.graph import load_graph
from irisnav.launcher import Child, Supervisor
from services.common.errors import BadInput
from services.common.settings import load_toml

ROOT = Path(__file__).resolve().parents[1]
LOCAL = ROOT / "deploy" / "local.toml"
OR = ROOT / "deploy" / "or.toml"


def test_a_one_machine_graph_runs_its_processes_as_peers_of_the_launchers_router() -> None:
    g = load_graph(LOCAL, "one machine", router="tcp/127.0.0.1:7500")
    assert g.services() == ["router", "detect", "fit", "pose", "arm", "recorder", "capture"]
    assert g.argv("router") == [sys.executable, "-m", "irisnav", "router", "--listen", "tcp/127.0.0.1:7500",
                                "--cell", "or1", "--name", "router"]
    assert g.argv("fit") == [sys.executable, "-m", "services.fit", "--mode", "peer", "--connect", "tcp/127.0.0.1:7500",
                             "--listen", "tcp/127.0.0.1:0", "--cell", "or1", "--camera", "cam0", "--name", "fit"]
    assert g.startup_timeout_s == 60 and g.machine_of("fit") == ""


def test_a_graph_of_several_machines_names_each_ones_services() -> None:
    g = load_graph(OR, "machines")
    assert g.services("robot-pc") == ["arm"] and g.machine_of("capture") == "camera-pc"
    assert g.expected() == ["capture", "router", "detect", "fit", "pose", "recorder", "arm"]
    assert g.base_dir == str(OR.parent)


def test_each_tool_names_the_layout_it_runs(tmp_path: Path) -> None:
    with pytest.raises(BadInput, match=r"or\.toml: it spreads its services over machines"):
        load_graph(OR, "one machine")
    with pytest.raises(BadInput, match=r"local\.toml: it lists no \[\[machine\]\]"):
        load_graph(LOCAL, "machines")


@pytest.mark.parametrize(("text", "reason"), [
    ('router = "tls/x:7447"\ntls_dir = "/t"\n[[process]]\nname = "a"\nargs = []\n',
     r"unknown field `tls_dir` - at `\$` \(a key of graphs of several machines"),
    ('[[process]]\nname = "a"\nargs = []\nidentity = "b"\n', r"unknown field `identity` - at `\$\.process\[0\]`"),
    ('router = "tls/x:7447"\n[[machine]]\nname = "m"\nzenoh_config = "z"\n[[machine.service]]\nname = "a"\n'
     'args = []\nrouter = true\nrestart = "never"\n',
     r"unknown field `restart` - at `\$\.machine\[0\]\.service\[0\]` \(a key of one-machine graphs"),
    ('[[machine]]\nname = "m"\nzenoh_config = "z"\n', "missing required field `router`"),
    ('[[process]]\nname = "a"\nargs = "x"\n', r"Expected `array`, got `str` - at `\$\.process\[0\]\.args`"),
    ('[[process]]\nname = "a"\nargs = []\n[[process]]\nname = "a"\nargs = []\n', "process names must be unique"),
    ('cell = "or/1"\n', "cell name 'or/1'"),
    ('[[process]]\nname = "a"\nargs = []\nnice = 25\n', r"process 'a': nice = 25 is outside 0\.\.19"),
])
def test_bad_graphs_name_the_file_and_the_key(tmp_path: Path, text: str, reason: str) -> None:
    f = tmp_path / "g.toml"
    f.write_text(text)
    with pytest.raises(BadInput, match=reason) as err:
        load_graph(f)
    assert str(f) in str(err.value)


def test_a_toml_syntax_error_names_the_file_and_the_line(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text('cell = "or1"\nrouter = tcp\n')
    with pytest.raises(BadInput, match=r"graph file .*c\.toml cannot be read: .*line 2"):
        load_toml(f, "graph file")
    with pytest.raises(BadInput, match=r"config file .*nope\.toml does not exist"):
        load_toml(tmp_path / "nope.toml", "config file")


def test_a_process_with_nice_runs_at_that_lower_priority(tmp_path: Path) -> None:
    f = tmp_path / "g.toml"
    f.write_text('router = "tcp/127.0.0.1:1"\n[[process]]\nname = "rig"\nalive = false\nnice = 7\n'
                 'args = ["-c", "import os, time; print(os.nice(0), flush=True)"]\n')
    graph = load_graph(f)
    assert graph.process[0].nice == 7
    sup = Supervisor(graph, tmp_path / "logs")
    child = Child(graph.process[0], [sys.executable, *graph.process[0].args])
    sup._spawn(child)
    assert child.proc is not None and child.proc.wait(timeout=20) == 0
    assert int((tmp_path / "logs" / "rig.log").read_text().split()[-1]) == os.nice(0) + 7
