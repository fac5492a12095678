"""Mutual TLS and access control across machines: the certificate script, TLS-only configs whose
access-control table gives each arm key to exactly one identity, and, in network namespaces,
intruders (no certificate, plaintext, a valid certificate of another identity) that reach nobody."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from irisnav.graph import load_graph
from irisnav.tools.orlab import ROUTER_IP, Watcher
from schemas import DecodeError, decode_any
from services.recorder.mcaplog import LogReader
from tests.netns import GRAPH, MAKE_CERTS, ROOT, Rig, certs, ensure_tools, rig  # noqa: F401

ZENOH = ROOT / "deploy" / "zenoh"
KEY = "irisnav/or1/cam0/{}"
ARM_KEY = "irisnav/or1/arm/{}"


def _openssl(*args: str) -> str:
    return subprocess.run(["openssl", *args], check=True, capture_output=True, text=True).stdout


def test_make_certs_makes_a_ca_and_one_identity_per_name(tmp_path: Path) -> None:
    ensure_tools()
    out = tmp_path / "tls"
    r = subprocess.run([str(MAKE_CERTS), str(out), "--router-san", "DNS:vision-pc,IP:10.1.2.3", "router", "pose"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    for name in ("router", "pose"):
        assert "OK" in _openssl("verify", "-CAfile", str(out / "ca.crt"), str(out / f"{name}.crt"))
        assert f"CN = {name}" in _openssl("x509", "-in", str(out / f"{name}.crt"), "-noout", "-subject")
        assert (out / f"{name}.key").stat().st_mode & 0o077 == 0, "private keys are readable by their owner only"
    san = _openssl("x509", "-in", str(out / "router.crt"), "-noout", "-ext", "subjectAltName")
    assert "DNS:vision-pc" in san and "IP Address:10.1.2.3" in san
    ca = (out / "ca.crt").read_bytes()
    r = subprocess.run([str(MAKE_CERTS), str(out), "operator"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and (out / "ca.crt").read_bytes() == ca, "a second run reuses the CA"
    assert "OK" in _openssl("verify", "-CAfile", str(out / "ca.crt"), str(out / "operator.crt"))
    bad = subprocess.run([str(MAKE_CERTS), str(out), "no/slash"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "no/slash" in bad.stderr


def _config(name: str) -> dict[str, Any]:
    conf = zenoh.Config.from_file(str(ZENOH / f"{name}.json5"))

    def get(key: str) -> Any:
        return json.loads(conf.get_json(key))

    return {"mode": get("mode"), "connect": get("connect/endpoints"), "listen": get("listen/endpoints"),
            "protocols": get("transport/link/protocols"), "tls": get("transport/link/tls"),
            "acl": get("access_control")}


def _allowed(acl: dict[str, Any], identity: str, message: str, flow: str, key: str) -> bool:
    """Does the access-control table let ``identity`` do ``message`` (put...) on ``key``?"""
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"] for s in acl["subjects"] if identity in s.get("cert_common_names", [])}
    verdict = acl["default_permission"] == "allow"
    for policy in acl["policies"]:
        if not subjects & set(policy["subjects"]):
            continue
        for rid in policy["rules"]:
            r = rules[rid]
            if message in r["messages"] and flow in r.get("flows", ["ingress", "egress"]) and any(
                    zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in r["key_exprs"]):
                if r["permission"] == "deny":
                    return False
                verdict = True
    return verdict


def test_machine_configs_are_mutual_tls_only_and_each_arm_key_has_one_writer() -> None:
    dep = load_graph(GRAPH)
    configs = {n: _config(n) for n in ("router", "camera-pc", "vision-pc", "robot-pc")}
    endpoints = [dep.router] + [m.connect for m in dep.machine if m.connect]
    for name, c in configs.items():
        endpoints += c["connect"] + c["listen"]
        assert c["protocols"] == ["tls"], f"{name}: only TLS links"
        assert c["tls"]["enable_mtls"] is True and c["tls"]["root_ca_certificate"], name
        assert c["mode"] == ("router" if name == "router" else "client"), name
        if name != "router":
            assert c["tls"]["verify_name_on_connect"] is True, name
    assert endpoints and all(e.startswith("tls/") for e in endpoints), f"plaintext endpoint in {endpoints}"
    text = " ".join(p.read_text() for p in ZENOH.glob("*.json5")) + (ROOT / "deploy" / "or.toml").read_text()
    assert not any(f'"{proto}/' in text for proto in ("tcp", "udp", "ws", "unixsock-stream")), "plaintext endpoint"

    acl = configs["router"]["acl"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    identities = [s for s in dep.services() if s != "router"] + ["operator", "intruder"]
    assert {s["id"] for s in acl["subjects"]} == set(identities) - {"intruder"}

    def writers(key: str) -> set[str]:
        return {i for i in identities if _allowed(acl, i, "put", "ingress", key)}

    assert writers(KEY.format("eye")) == {"pose"}, "only pose may send the arm's motion input"
    assert writers(ARM_KEY.format("enable")) == {"operator"}
    assert writers(ARM_KEY.format("state")) == {"arm"}
    assert writers(ARM_KEY.format("target")) == {"arm"}
    assert writers(KEY.format("image")) == {"capture"}
    for service in identities[:-1]:  # every identity may announce only itself
        alive = {i for i in identities if _allowed(acl, i, "liveliness_token", "ingress",
                                                   f"irisnav/or1/alive/{service}")}
        assert alive == ({service} if service != "operator" else set())
    assert not any(_allowed(acl, "intruder", m, f, KEY.format("eye")) for m in ("put", "declare_subscriber")
                   for f in ("ingress", "egress"))


def _positions(states: list[dict[str, Any]]) -> np.ndarray:
    return np.array([s["tcp_mm"] for s in states])


def _counter(w: Watcher, service: str, key: str) -> int:
    reports = w.health(service)
    return int(reports[-1]["counters"].get(key, 0)) if reports else 0


def _wait_health_after(w: Watcher, service: str, t_ns: int) -> dict[str, int]:
    rec = w.wait(lambda: [h for h in w.health(service) if h["stamp_ns"] > t_ns], 10, f"{service} health")
    counters: dict[str, int] = rec[-1]["counters"]
    return counters


def test_intruders_reach_no_one_and_the_arm_does_not_move(rig: Rig) -> None:  # noqa: F811
    for name in ("router", "arm", "recorder"):
        rig.start(name)
    w = rig.watch()
    w.wait(lambda: {"router", "arm", "recorder"} <= w.alive(), 30, "router, arm and recorder alive")

    # the legitimate path works: the operator enables, pose's eye poses move the arm
    r = rig.operator("enable")
    assert r.returncode == 0 and "arm confirmed enable" in r.stdout, r.stdout + r.stderr
    t0 = time.time_ns()
    assert rig.publish("vision-pc", "pose", "eyes", 1.5).finish(30)["sent"] > 20
    moved = _positions(w.arm(t0))
    assert np.linalg.norm(moved[-1] - moved[0]) > 5.0, "the enabled arm follows pose's eye poses"
    time.sleep(0.5)  # poses are stale now: the arm holds

    # 1. eye poses from the intruder machine: no certificate, plaintext, a stranger's certificate,
    #    and the recorder's (valid, known, but not allowed to publish poses)
    before = _wait_health_after(w, "arm", time.time_ns())
    t1 = time.time_ns()
    plain = rig.logs / "plaintext.json5"
    plain.write_text('{ mode: "client", scouting: { multicast: { enabled: false } },'
                     ' transport: { link: { protocols: ["tcp"] } } }')
    plaintext = ["--zenoh-config", str(plain), "--connect", f"tcp/{ROUTER_IP}:7447"]
    agents = [rig.publish("intruder", None, "eyes", 2.0),
              rig.publish("intruder", "intruder", "eyes", 2.0),
              rig.publish("intruder", "recorder", "eyes", 2.0),
              rig.publish("intruder", None, "eyes", 2.0, bus=plaintext, tag="plaintext-eyes"),
              rig.publish("intruder", "intruder", "target", 2.0)]
    reports = [a.finish(6) for a in agents]
    assert reports[0] == {} and reports[3] == {}, "no certificate or plaintext: no session at all"
    assert reports[1]["sent"] > 20 and reports[2]["sent"] > 20 and reports[4]["sent"] > 20
    assert reports[2]["matching"], "the recorder identity sees the arm's subscription, so its poses were sent"
    after = _wait_health_after(w, "arm", time.time_ns())
    assert after.get("received.eye", 0) == before.get("received.eye", 0), "an intruder's eye pose reached the arm"
    held = w.arm(t1)
    assert held and all(s["limit"] == "stale_pose" and s["mode"] == "holding" for s in held)
    assert np.ptp(_positions(held), axis=0).max() < 1e-6, "the arm moved on an intruder's poses"

    # 2. enable and e-stop from a stranger and from the recorder identity, with the arm disabled
    r = rig.operator("disable")
    assert r.returncode == 0 and "arm confirmed disable" in r.stdout, r.stdout + r.stderr
    before = _wait_health_after(w, "arm", time.time_ns())
    t2 = time.time_ns()
    agents = [rig.publish("intruder", "intruder", "enable", 1.5, rate=10),
              rig.publish("intruder", "recorder", "estop", 1.5, rate=10),
              rig.publish("intruder", "intruder", "eyes", 1.5)]
    assert all(a.finish(8)["sent"] >= 10 for a in agents)
    after = _wait_health_after(w, "arm", time.time_ns())
    assert after.get("received.arm/enable", 0) == before.get("received.arm/enable", 0)
    states = w.arm(t2)
    assert states and all(s["mode"] == "disabled" and not s["enabled"] for s in states), "an intruder's command won"
    assert np.ptp(_positions(states), axis=0).max() < 1e-6

    # the recorder, subscribed to everything, logged none of the intruders' messages
    rig.procs["recorder"].terminate()
    assert rig.procs["recorder"].wait(15) == 0
    frames: set[str] = set()
    for m in LogReader(Path(rig.dep.settings).parent / "or1.mcap"):
        try:
            frames.add(decode_any(m.payload, m.encoding).header.frame_id)
        except DecodeError:
            frames.add("undecodable")
    assert {"pose-eyes", "operator", "base"} <= frames, frames
    intruders = {"None-eyes", "intruder-eyes", "recorder-eyes", "plaintext-eyes", "intruder-target",
                 "intruder-enable", "recorder-estop"}
    assert not frames & (intruders | {"undecodable"}), frames
