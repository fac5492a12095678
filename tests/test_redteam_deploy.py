"""Red team, the OR deployment (issue 12, requirements 10-13): one Unix user per service, the documented
certificate and firewall commands, access control naming the cell, staggered certificate expiry with a warning
30 days ahead, and an e-stop that is never given up on.

Limits: these run the documented commands literally where they can run here (make-certs.sh, the status
command loop); the documented nftables rules are applied literally in the netns lab by
tests/test_redteam_firewall.py; systemd's users are not run here."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from schemas import ArmEnable, ArmState, Header, Pose, Quaternion, Vector3

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "deploy/README.md").read_text()


def json5_rules() -> list[dict[str, Any]]:
    """The router's access-control rules (the JSON5 file without its comments and trailing commas)."""
    text = (ROOT / "deploy/zenoh/router.json5").read_text()
    text = re.sub(r"//[^\n]*", "", text)
    text = re.sub(r",(\s*[}\]])", r"\1", text)
    text = re.sub(r"([{,]\s*)([A-Za-z_]+)\s*:", r'\1"\2":', text)
    return list(json.loads(text)["access_control"]["rules"])


def openssl(*args: str) -> str:
    return subprocess.run(["openssl", *args], capture_output=True, text=True, check=True).stdout


# ---- 10. one Unix user per service: the router's key is not the vision services' ------------------------------
def test_each_service_runs_as_its_own_user_and_reads_only_its_own_key() -> None:
    unit = (ROOT / "deploy/systemd/irisnav@.service").read_text()
    assert re.search(r"^User=irisnav-%i$", unit, re.M), "one Unix user per service (irisnav@detect -> irisnav-detect)"
    loop = re.search(r"for s in ([a-z ]+); do\n\s+useradd [^\n]*irisnav-\$s", README)
    assert loop and {"router", "detect", "recorder"} <= set(loop.group(1).split()), "a user per vision service"
    assert re.search(r"chown irisnav-\$s[^\n]*\$s\.key", README) and "chmod 600" in README
    assert "forged frames" in README and "capture" in README  # what a stolen capture identity can do


# ---- 11. the documented certificate command gives the vision PC's services a name they dial -----------------------
def test_the_documented_certificate_command_covers_localhost(tmp_path: Path) -> None:
    m = re.search(r"^deploy/tls/make-certs\.sh (.+)$", README, re.M)
    assert m, "deploy/README.md shows the make-certs.sh command"
    args = shlex.split(m.group(1))
    args[0] = str(tmp_path / "certs")
    subprocess.run(["bash", str(ROOT / "deploy/tls/make-certs.sh"), *args], check=True, capture_output=True)
    san = openssl("x509", "-in", str(tmp_path / "certs/router.crt"), "-noout", "-ext", "subjectAltName")
    graph = (ROOT / "deploy/or.toml").read_text()
    dialled = re.search(r'connect = "tls/([^:]+):7447"', graph)
    assert dialled and f"DNS:{dialled.group(1)}" in san, san  # the vision PC's services dial tls/localhost:7447
    assert "DNS:vision-pc" in san


def test_the_documented_firewall_keeps_loopback_and_operator_consoles() -> None:
    """The text of the rules (what they let through is tested in the lab: tests/test_redteam_firewall.py)."""
    nft = README[README.index("table inet irisnav"):]
    nft = nft[:nft.index("```")]
    accept_lo = nft.index('iif "lo" accept') if 'iif "lo" accept' in nft else nft.index("iif lo accept")
    assert accept_lo < nft.index("tcp dport 7447")
    assert "policy drop" in nft, "what is not let in is dropped"
    assert "consoles" in nft.lower() or "operator" in nft.lower()


# ---- 12. access control names the cell; certificates expire on different days; status warns ahead -------------
def test_access_control_rules_name_the_cell() -> None:
    cell = re.search(r'^cell = "([^"]+)"', (ROOT / "deploy/or.toml").read_text(), re.M)
    assert cell
    for rule in json5_rules():
        for k in rule["key_exprs"]:
            assert k.startswith(f"irisnav/{cell.group(1)}/"), (rule["id"], k)
    assert "dedicated CA" in README


def test_certificates_expire_on_staggered_days(tmp_path: Path) -> None:
    subprocess.run(["bash", str(ROOT / "deploy/tls/make-certs.sh"), str(tmp_path)], check=True, capture_output=True)
    ends = {p.stem: openssl("x509", "-in", str(p), "-noout", "-enddate").strip()
            for p in tmp_path.glob("*.crt") if p.stem != "ca"}
    assert len(ends) >= 8 and len(set(ends.values())) == len(ends), ends


def test_status_warns_30_days_before_a_certificate_expires(tmp_path: Path) -> None:
    from irisnav.status import Status, build_parser, own_cert_warnings
    from services.common.run import TLS_DAYS_LEFT, cert_days_left

    subprocess.run(["bash", str(ROOT / "deploy/tls/make-certs.sh"), str(tmp_path), "--days", "20", "operator"],
                   check=True, capture_output=True)
    days = cert_days_left(str(tmp_path / "operator.crt"))
    assert days is not None and days < 30
    args = build_parser().parse_args(["--tls-ca", str(tmp_path / "ca.crt"), "--tls-cert",
                                      str(tmp_path / "operator.crt"), "--tls-key", str(tmp_path / "operator.key")])
    assert any("operator certificate" in w and "expires" in w for w in own_cert_warnings(args))
    st = Status()  # a service whose certificate runs out soon says so in its health; status warns
    from schemas import Health, encode

    h = Health(header=Header(-1, time.time_ns()), service="arm", counters={TLS_DAYS_LEFT: 12})
    payload, enc = encode(h)
    st.on_message(SimpleNamespace(key_expr="irisnav/or1/health/arm", encoding=enc,  # type: ignore[arg-type]
                                  payload=SimpleNamespace(to_bytes=lambda: payload)))
    assert any("arm: its certificate expires in 12 days" in w for w in st.snapshot(["arm"], 1.0)["warnings"])


# ---- 13. an e-stop is resent until it is confirmed, however long that takes -------------------------------------
def test_estop_keeps_trying_through_a_long_outage() -> None:
    from irisnav.status import build_parser, command_arm

    args = build_parser().parse_args(["--estop", "--operator", "Dr. A"])  # --confirm-timeout stays at 3 s
    status = SimpleNamespace(lock=threading.Lock(), arm=None)
    sent: list[ArmEnable] = []
    t0 = time.monotonic()

    def on_put(topic: str, msg: ArmEnable) -> None:
        sent.append(msg)
        if time.monotonic() - t0 > 4.5:  # the outage ends after 4.5 s: the arm receives it and confirms
            with status.lock:
                status.arm = ArmState(header=Header(1, time.time_ns()), mode="estop", limit="estop",
                                      tcp=Pose(Vector3(0.0, 0.0, 0.0), Quaternion(0.0, 0.0, 0.0, 1.0)),
                                      estop_ns=msg.issued_ns)

    svc = SimpleNamespace(stop=threading.Event(), publisher=SimpleNamespace(wait_matching=lambda *a: False,
                                                                             put=on_put))
    said: list[str] = []
    assert command_arm(svc, status, args, said.append) is True  # type: ignore[arg-type]
    assert time.monotonic() - t0 > 4.5 and len(sent) >= 9
    assert len({m.command_id for m in sent}) == 1 and all(m.estop for m in sent)
    assert any("still sending" in s for s in said), said


def test_estop_stops_only_when_the_operator_stops_it() -> None:
    from irisnav.status import build_parser, command_arm

    args = build_parser().parse_args(["--estop"])
    status = SimpleNamespace(lock=threading.Lock(), arm=None)
    svc = SimpleNamespace(stop=threading.Event(), publisher=SimpleNamespace(wait_matching=lambda *a: False,
                                                                             put=lambda t, m: None))
    threading.Timer(1.0, svc.stop.set).start()  # the operator's Ctrl-C
    t0 = time.monotonic()
    assert command_arm(svc, status, args, lambda s: None) is False  # type: ignore[arg-type]
    assert time.monotonic() - t0 == pytest.approx(1.0, abs=0.5)
