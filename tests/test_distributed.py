"""A distributed run: the parameter level on "another host", and several arms on one network.

The "hosts" are two network namespaces this test creates (``ip netns`` + a veth pair, as root):
the servo's host A runs the launcher, its zenoh router, the emulator and the servo (CAN on A's
own loopback); host B runs only the parameter level, which reaches A's router over the veth
link, by TCP and by TLS (certificates generated here with ``openssl``). The veth addresses
inside these namespaces are the only non-loopback addresses any test uses; the host's own
namespace is never touched. Skipped, with the reason, where namespaces are not permitted.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.harness import REPO, free_tcp_port, free_udp_port

EXAMPLES = REPO / "examples"


@dataclass(frozen=True)
class Hosts:
    a: str  # namespace of the servo's host
    b: str  # namespace of the parameter level
    addr_a: str
    addr_b: str

    def exec_prefix(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True)


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2): cannot create network namespaces")
    tag = f"{os.getpid() % 10000}"
    h = Hosts(a=f"opsA{tag}", b=f"opsB{tag}", addr_a=f"10.213.{os.getpid() % 250}.1",
              addr_b=f"10.213.{os.getpid() % 250}.2")
    made = _ip("netns", "add", h.a)
    if made.returncode != 0:
        pytest.skip(f"network namespaces not permitted here (`ip netns add` failed: {made.stderr.strip()}); "
                    "run as root to test the distributed run")
    try:
        steps = [("netns", "add", h.b),
                 ("link", "add", f"veth{tag}a", "type", "veth", "peer", "name", f"veth{tag}b"),
                 ("link", "set", f"veth{tag}a", "netns", h.a), ("link", "set", f"veth{tag}b", "netns", h.b),
                 ("-n", h.a, "addr", "add", f"{h.addr_a}/30", "dev", f"veth{tag}a"),
                 ("-n", h.b, "addr", "add", f"{h.addr_b}/30", "dev", f"veth{tag}b"),
                 ("-n", h.a, "link", "set", f"veth{tag}a", "up"), ("-n", h.b, "link", "set", f"veth{tag}b", "up"),
                 ("-n", h.a, "link", "set", "lo", "up"), ("-n", h.b, "link", "set", "lo", "up")]
        for step in steps:
            r = _ip(*step)
            if r.returncode != 0:
                pytest.skip(f"cannot build the two-host network (`ip {' '.join(step)}`: {r.stderr.strip()})")
        yield h
    finally:
        for ns in (h.a, h.b):
            pids = _ip("netns", "pids", ns).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), 9)
                except (ProcessLookupError, ValueError):
                    pass
            _ip("netns", "del", ns)  # deletes the veth pair with it


def make_certs(d: Path, server_ip: str) -> dict[str, str]:
    if shutil.which("openssl") is None:
        pytest.skip("no openssl command: cannot generate the TLS test certificates")
    d.mkdir(parents=True, exist_ok=True)

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "1",
        "-subj", "/CN=opspace test CA")
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router.key", "-out", "router.csr",
        "-subj", "/CN=opspace router")
    (d / "ext.cnf").write_text(f"subjectAltName=IP:{server_ip},IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
                               "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n")
    run("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
        "-out", "router.pem", "-days", "1", "-extfile", "ext.cnf")
    return {"root_ca_certificate": str(d / "ca.pem"), "listen_certificate": str(d / "router.pem"),
            "listen_private_key": str(d / "router.key")}


def toml_value(v) -> str:
    return json.dumps(v)


def write_stack(path: Path, hosts: Hosts, link_endpoint: str, local_endpoint: str, tls: dict | None) -> Path:
    lines = ['mode = "lockstep"', "servo_rate_hz = 500.0", "params_rate_hz = 100.0",
             "[bus]", 'interface = "udp_loopback"', f'channel = "239.74.{os.getpid() % 250}.7:{free_udp_port()}"',
             "[zenoh]", f"connect = [{toml_value(local_endpoint)}]"]
    if tls:
        lines += ["[zenoh.tls]"] + [f"{k} = {toml_value(v)}" for k, v in tls.items()]
    lines += ["[supervisor]", f"router_listen = [{toml_value(local_endpoint)}, {toml_value(link_endpoint)}]",
              "[supervisor.processes.params]", f"wrapper = {toml_value(hosts.exec_prefix(hosts.b))}",
              f"zenoh_connect = [{toml_value(link_endpoint)}]"]
    path.write_text("\n".join(lines) + "\n")
    return path


def run_across_the_link(hosts: Hosts, tmp_path: Path, scheme: str, tls: dict | None) -> dict:
    link = f"{scheme}/{hosts.addr_a}:{free_tcp_port()}"
    local = f"tcp/127.0.0.1:{free_tcp_port()}"
    conf = write_stack(tmp_path / "stack.toml", hosts, link, local, tls)
    out = tmp_path / "out"
    # a short scenario (hold, goto 0.2 m) in lockstep: the run is about where the coefficients come
    # from (each cycle's over the link, the servo waiting for them), not about timing. In real time
    # one of this VM's 50-100 ms stalls tripped the drives' SYNC watchdog now and then (a fault of
    # the machine, not of the link), failing a fresh-clone run
    scenario = tmp_path / "goto.toml"
    scenario.write_text('name = "goto"\ninitial_q = "qn"\n'
                        '[[task]]\nkind = "hold"\nname = "start"\nduration_s = 0.3\n'
                        '[[task]]\nkind = "goto"\nname = "goto"\noffset_m = [-0.1, 0.15, 0.0866]\n'
                        'rotate_deg = [0.0, 0.0, 20.0]\nduration_s = 2.0\nsettle_s = 0.3\n')
    cmd = [*hosts.exec_prefix(hosts.a), sys.executable, "-m", "tools.cli", "run", str(scenario),
           "--config", str(conf), "--out", str(out), "--quiet", "--timeout", "120"]
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    report_path = out / "report.json"
    assert report_path.exists(), r.stdout[-3000:] + r.stderr[-3000:]
    report = json.loads(report_path.read_text())
    params = report["wallclock"]["params"]  # lockstep: the parameter level's own result, with its host
    # the parameter level really ran on host B
    assert params["host"]["net_namespace"] == f"net:[{os.stat(f'/run/netns/{hosts.b}').st_ino}]"
    servo_ns = subprocess.run([*hosts.exec_prefix(hosts.a), "readlink", "/proc/self/ns/net"], capture_output=True,
                              text=True).stdout.strip()
    assert params["host"]["net_namespace"] != servo_ns
    # ... and the scenario completed on its coefficients
    assert not report["faults"], report["faults"]
    assert all(not s.get("missing") for s in report["segments"]) and report["segments"]
    assert report["counters"]["servo"]["coefficients_used"] > 100
    age = report["timing"]["coefficient_age_ms"]
    assert 0 < age["p50"] < 1e3
    print(f"{scheme} link: coefficient age p50 {age['p50']:.2f} p99 {age['p99']:.2f} max {age['max']:.2f} ms; "
          f"report ok={report['ok']}; exit {r.returncode}")
    return report


def test_params_on_another_host_over_tcp(hosts, tmp_path):
    run_across_the_link(hosts, tmp_path, "tcp", None)


def test_params_on_another_host_over_tls(hosts, tmp_path):
    certs = make_certs(tmp_path / "certs", hosts.addr_a)
    run_across_the_link(hosts, tmp_path, "tls", certs)


# --- several arms on one zenoh network -------------------------------------------------------------

def test_two_arms_share_one_router_without_crosstalk(session_can_config, can_config, zenoh_router, tmp_path):
    """Two lockstep stacks (robot names ``left`` and ``right``, each on its own CAN bus) run at once
    through one zenoh router. Lockstep is reproducible, so ``left``'s report must be exactly the
    report of the same stack run alone: any message of the other arm would change it."""
    from tools.runner import RunRequest, run_scenario

    def overrides(name: str, bus) -> dict:
        return {"mode": "lockstep", "robot": {"name": name}, "zenoh": {"connect": [zenoh_router]},
                "supervisor": {"host_router": False}, "bus": {"interface": bus.interface, "channel": bus.channel}}

    results: dict[str, dict] = {}

    def run(name: str, bus, path: Path, tag: str) -> None:
        report, _ = run_scenario(RunRequest(path, None, overrides(name, bus), tmp_path / tag, echo=False))
        report.pop("wallclock")
        results[tag] = report

    run("left", session_can_config, EXAMPLES / "goto.toml", "alone")
    threads = [threading.Thread(target=run, args=("left", session_can_config, EXAMPLES / "goto.toml", "left")),
               threading.Thread(target=run, args=("right", can_config, EXAMPLES / "circle.toml", "right"))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(600)
    assert results["left"]["scenario"] == "goto" and results["right"]["scenario"] == "circle"
    assert results["left"]["ok"] and results["right"]["ok"]
    assert results["left"] == results["alone"]
