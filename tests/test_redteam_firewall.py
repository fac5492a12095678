"""Red team, the OR deployment (issue 12, requirement 11): the vision PC's nftables rules of deploy/README.md,
applied literally in the network-namespace lab.

The rules are read from the README's text (the ``table inet irisnav`` block), and so are the addresses they name
(the vision PC's from the ``/etc/hosts`` line, the camera and robot PCs' and the consoles' subnet from the rules),
so the documentation and this test cannot drift apart. The lab gives its machines those addresses: vision-pc
(router), camera-pc, robot-pc (the arm, simulated UR5e), an operator console elsewhere on the OR network, and an
intruder outside it (another subnet on the same switch, routed directly). Certificates come from the README's own
make-certs command, every link is mutual TLS with the deploy/zenoh configurations.

It proves, with the rules in force: an operator's e-stop is confirmed by the arm from the vision PC's own console
(loopback, by ``localhost`` and by its address) and from a console on the OR network; the camera PC reaches the
router and its time server (NTP); the vision PC's own outgoing connections work; and the rest is dropped (no
answer at all): the router's port from outside the OR network, a port nobody is allowed (a Rerun server bound to
every interface by mistake), NTP from a console, SSH from outside. Before the rules, the same probes all get
through, so a drop is the rules' doing. Needs root (network namespaces; CI runs as root) and installs nftables
with apt if missing.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from irisnav.graph import load_graph
from irisnav.tools.netns import NetLab
from irisnav.tools.orlab import write_settings
from irisnav.tools.procs import stop
from tests.netns import GRAPH, ROOT, ensure_tools

README = (ROOT / "deploy/README.md").read_text()
ROUTER_PORT = 7447
NTP_PORT = 123
SSH_PORT = 22
STRAY_PORT = 9876  # a port no rule allows: e.g. the recorder's Rerun server bound to every interface
OUT_PORT = 8080  # a service on the camera PC that the vision PC dials

#: one probe from inside a machine: "open" (answered), "dropped" (no answer), "refused", "error ..."
PROBE = r"""
import socket, sys
host, port, proto = sys.argv[1], int(sys.argv[2]), sys.argv[3]
s = socket.socket(socket.AF_INET, socket.SOCK_STREAM if proto == "tcp" else socket.SOCK_DGRAM)
s.settimeout(1.5)
try:
    if proto == "tcp":
        s.connect((host, port))
    else:
        s.sendto(b"ping", (host, port))
        s.recvfrom(64)
    print("open")
except TimeoutError:
    print("dropped")
except ConnectionRefusedError:
    print("refused")
except OSError as exc:
    print("error", exc)
"""

#: listeners inside a machine: tcp:PORT accepts and closes, udp:PORT echoes
LISTEN = r"""
import selectors, socket, sys
sel = selectors.DefaultSelector()
for spec in sys.argv[1:]:
    proto, port = spec.split(":")
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM if proto == "tcp" else socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("0.0.0.0", int(port)))
    if proto == "tcp":
        s.listen(16)
    sel.register(s, selectors.EVENT_READ, proto)
print("listening", flush=True)
while True:
    for key, _ in sel.select():
        if key.data == "tcp":
            conn, _ = key.fileobj.accept()
            conn.close()
        else:
            data, addr = key.fileobj.recvfrom(64)
            key.fileobj.sendto(data, addr)
"""


def readme_rules() -> str:
    """The nftables table of deploy/README.md, exactly as written there."""
    start = README.index("table inet irisnav")
    assert README.rindex("```", 0, start) > README.rindex("\n\n", 0, start), "the rules are in a code block"
    return README[start:README.index("```", start)]


def readme_addresses(rules: str) -> dict[str, str]:
    """The addresses the README gives the machines (the /etc/hosts line, the rules' own)."""
    vision = re.search(r"`/etc/hosts`: `(\d+\.\d+\.\d+\.\d+) vision-pc`", README)
    pcs = re.search(r"ip saddr \{ ([\d.]+), ([\d.]+) \} accept\s+# camera PC, robot PC", rules)
    consoles = re.search(r"tcp dport 7447 ip saddr ([\d.]+)\.0/24 accept\s+# operator consoles", rules)
    assert vision and pcs and consoles, "the README names the vision PC, the camera and robot PCs, the consoles"
    assert consoles.group(1) == vision.group(1).rpartition(".")[0], "the consoles are on the vision PC's subnet"
    return {"vision-pc": vision.group(1), "camera-pc": pcs.group(1), "robot-pc": pcs.group(2),
            "subnet": consoles.group(1)}


def readme_make_certs(out: Path) -> Path:
    """The README's certificate command, literally (into ``out``)."""
    m = re.search(r"^deploy/tls/make-certs\.sh (.+)$", README, re.M)
    assert m
    args = shlex.split(m.group(1))
    args[0] = str(out)
    subprocess.run(["bash", str(ROOT / "deploy/tls/make-certs.sh"), *args], check=True, capture_output=True,
                   timeout=120)
    return out


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[tuple[NetLab, dict[str, str]]]:
    ensure_tools({"nft": "nftables"})
    addrs = readme_addresses(readme_rules())
    host = {name: int(addrs[name].rpartition(".")[2]) for name in ("vision-pc", "camera-pc", "robot-pc")}
    console = next(h for h in range(20, 255) if h not in host.values())
    octets = [int(x) for x in addrs["subnet"].split(".")]
    outside = ".".join(map(str, [*octets[:2], (octets[2] + 10) % 256]))
    with NetLab(subnet=addrs["subnet"]) as net:
        for name, h in host.items():
            net.add(name, h)
        net.add("console", console)
        net.add("intruder", 5, subnet=outside)  # outside the OR network, on the same switch
        net.route("vision-pc", f"{outside}.0/24")
        net.route("intruder", f"{addrs['subnet']}.0/24")
        yield net, addrs


def probe(net: NetLab, machine: str, host: str, port: int, proto: str = "tcp") -> str:
    r = net.run(machine, [sys.executable, "-c", PROBE, host, str(port), proto], timeout_s=30)
    return r.stdout.strip() or f"error {r.stderr.strip()[-300:]}"


def listen(net: NetLab, machine: str, logs: Path, *specs: str) -> subprocess.Popen[bytes]:
    log = logs / f"listen-{machine}-{len(list(logs.glob('listen-*')))}.log"
    p = net.spawn(machine, ["-c", LISTEN, *specs], log)
    deadline = time.monotonic() + 20.0
    while "listening" not in (log.read_text() if log.exists() else ""):
        assert p.poll() is None and time.monotonic() < deadline, log.read_text() if log.exists() else "no log"
        time.sleep(0.05)
    return p


def estop(net: NetLab, machine: str, args: list[str]) -> subprocess.CompletedProcess[str]:
    """``irisnav status --estop`` as the operator on ``machine`` (it resends until the arm confirms)."""
    return net.run(machine, [sys.executable, "-m", "irisnav", "status", "--estop", "--operator", "firewall-test",
                             "--window", "0.1", *args], timeout_s=60)


def test_the_documented_firewall_passes_loopback_consoles_and_the_estop_and_drops_the_rest(
        tmp_path: Path, lab: tuple[NetLab, dict[str, str]]) -> None:
    net, addrs = lab
    vision = addrs["vision-pc"]
    intruder = "intruder"
    logs = tmp_path / "logs"
    logs.mkdir()
    listen(net, "camera-pc", logs, f"tcp:{OUT_PORT}")

    # before the rules: every probe gets through (the lab routes them all; a drop later is the rules' doing)
    before = listen(net, "vision-pc", logs, f"tcp:{ROUTER_PORT}", f"tcp:{SSH_PORT}", f"tcp:{STRAY_PORT}",
                    f"udp:{NTP_PORT}")
    for machine, port, proto in [(intruder, ROUTER_PORT, "tcp"), (intruder, SSH_PORT, "tcp"),
                                 ("console", STRAY_PORT, "tcp"), ("console", NTP_PORT, "udp")]:
        assert probe(net, machine, vision, port, proto) == "open", (machine, port, proto)
    stop([before])

    # the README's rules, literally, on the vision PC
    rules = tmp_path / "irisnav.nft"
    rules.write_text(readme_rules())
    for argv in (["nft", "-c", "-f", str(rules)], ["nft", "-f", str(rules)]):
        r = net.run("vision-pc", argv)
        assert r.returncode == 0, f"{' '.join(argv)}: {r.stderr}"
    listen(net, "vision-pc", logs, f"tcp:{SSH_PORT}", f"tcp:{STRAY_PORT}", f"udp:{NTP_PORT}")

    # the deployment itself, started after the rules: the router on the vision PC, the arm on the robot PC
    certs = readme_make_certs(tmp_path / "or1-tls")
    settings = write_settings(tmp_path / "settings.toml", tmp_path / "or1.mcap")
    dep = load_graph(GRAPH, router=f"tls/{vision}:{ROUTER_PORT}", tls_dir=str(certs), settings=str(settings),
                     lease_ms=1000)
    for name in ("router", "arm"):
        net.spawn(dep.machine_of(name), dep.argv(name)[1:], logs / f"{name}.log")

    def operator(config: str, connect: str) -> list[str]:
        return ["--zenoh-config", str(ROOT / "deploy/zenoh" / config), "--connect", connect, "--cell", dep.cell,
                "--camera", dep.camera, "--tls-ca", str(certs / "ca.crt"), "--tls-cert", str(certs / "operator.crt"),
                "--tls-key", str(certs / "operator.key")]

    # the e-stop path: the vision PC's own console (loopback, by name and by its address), a console on the network
    for machine, args in [("vision-pc", operator("vision-pc.json5", f"tls/localhost:{ROUTER_PORT}")),
                          ("vision-pc", operator("vision-pc.json5", f"tls/{vision}:{ROUTER_PORT}")),
                          ("console", operator("camera-pc.json5", f"tls/{vision}:{ROUTER_PORT}"))]:
        try:
            r = estop(net, machine, args)
        except subprocess.TimeoutExpired:
            pytest.fail(f"e-stop from {machine} ({args[3]}) never confirmed: the firewall blocks its path; "
                        f"router log: {(logs / 'router.log').read_text()[-1500:]}")
        assert "arm confirmed e-stop" in r.stdout, (machine, args[3], r.stdout[-1500:], r.stderr[-1500:])

    let_in = [("vision-pc", "127.0.0.1", ROUTER_PORT, "tcp"),   # loopback
              ("camera-pc", vision, ROUTER_PORT, "tcp"),        # camera PC -> router
              ("robot-pc", vision, ROUTER_PORT, "tcp"),         # robot PC -> router
              ("console", vision, ROUTER_PORT, "tcp"),          # an operator console on the OR network
              ("camera-pc", vision, NTP_PORT, "udp"),           # chrony: the vision PC is the camera PC's time server
              ("robot-pc", vision, NTP_PORT, "udp"),
              ("console", vision, SSH_PORT, "tcp"),             # an administrator on the OR network
              ("vision-pc", addrs["camera-pc"], OUT_PORT, "tcp")]  # the vision PC's own outgoing connections
    dropped = [(intruder, vision, ROUTER_PORT, "tcp"),           # the router from outside the OR network
               (intruder, vision, SSH_PORT, "tcp"),
               ("console", vision, STRAY_PORT, "tcp"),          # a port no rule allows
               ("console", vision, NTP_PORT, "udp")]            # NTP only for the camera and robot PCs
    got = {case: probe(net, case[0], case[1], case[2], case[3]) for case in let_in + dropped}
    assert {c: v for c, v in got.items() if c in let_in and v != "open"} == {}, got
    assert {c: v for c, v in got.items() if c in dropped and v != "dropped"} == {}, got
