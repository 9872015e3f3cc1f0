"""deploy/: systemd units (systemd-analyze verify and security), sysusers, certificates, no secrets in git."""

from __future__ import annotations

import os
import re
import shutil
import stat
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
UNITS = DEPLOY / "systemd"
TEMPLATE = UNITS / "pts-rig@.service"
SERVICES = ("camera", "servo", "target", "controller", "recorder", "bench")
VENV_BIN = "/opt/pts-rig/.venv/bin/"

needs_analyze = pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                                   reason="systemd-analyze not installed (Debian: apt-get install systemd)")


def unit_entries(path: Path) -> list[tuple[str, str, str]]:
    """(section, key, value) in file order. Not configparser: units repeat keys (SystemCallFilter=)."""
    out, section = [], ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.append((section, key.strip(), value.strip()))
    return out


def values(path: Path, key: str, section: str = "Service") -> list[str]:
    return [v for s, k, v in unit_entries(path) if s == section and k == key]


def one(path: Path, key: str, section: str = "Service") -> str:
    vs = values(path, key, section)
    assert len(vs) == 1, f"{path.name}: {key}= set {len(vs)} times"
    return vs[0]


def seconds(span: str) -> float:
    m = re.fullmatch(r"(\d+(?:\.\d+)?)(ms|s|min)?", span)
    assert m, f"not a simple time span: {span}"
    return float(m[1]) * {"ms": 1e-3, "s": 1.0, None: 1.0, "min": 60.0}[m[2]]


# -- the units' content ---------------------------------------------------------------------------

def test_template_unit_essentials():
    u = TEMPLATE
    assert one(u, "Type") == "notify"
    assert one(u, "NotifyAccess") == "main"
    assert 0.5 <= seconds(one(u, "WatchdogSec")) <= 10
    assert one(u, "Restart") == "on-failure"
    assert seconds(one(u, "RestartSec")) > 0
    assert one(u, "KillSignal") == "SIGTERM"
    assert seconds(one(u, "TimeoutStopSec")) >= 5  # the recorder must finish its MCAP summary
    assert one(u, "User") not in ("", "root", "0") and one(u, "Group") == "pts-rig"
    assert one(u, "EnvironmentFile") == "-/etc/pts-rig/rig.env"
    assert one(u, "ExecStart") == (f"{VENV_BIN}rig serve %i --rig ${{RIG_ID}} --config /etc/pts-rig/rig.toml "
                                   "--zenoh-config /etc/pts-rig/zenoh/%i.json5")
    assert one(u, "PartOf", "Unit") == "pts-rig.target"
    assert one(u, "WantedBy", "Install") == "pts-rig.target"


@pytest.mark.parametrize("unit", [TEMPLATE, UNITS / "pts-rig-router.service"], ids=lambda p: p.name)
def test_hardening(unit):
    for key, want in {"NoNewPrivileges": "yes", "ProtectSystem": "strict", "ProtectHome": "yes",
                      "PrivateTmp": "yes", "CapabilityBoundingSet": "", "RestrictNamespaces": "yes",
                      "SystemCallArchitectures": "native", "LockPersonality": "yes"}.items():
        assert one(unit, key) == want, key
    assert "@system-service" in values(unit, "SystemCallFilter")
    families = set(one(unit, "RestrictAddressFamilies").split())
    assert {"AF_UNIX", "AF_INET", "AF_INET6"} <= families <= {"AF_UNIX", "AF_INET", "AF_INET6", "AF_CAN",
                                                              "AF_NETLINK"}


def test_servo_can_use_can_and_camera_its_devices():
    assert "AF_CAN" in one(TEMPLATE, "RestrictAddressFamilies").split()
    cam = UNITS / "pts-rig@camera.service.d" / "10-devices.conf"
    assert one(cam, "SupplementaryGroups") == "video"
    assert one(cam, "PrivateDevices") == "no" and one(cam, "DevicePolicy") == "closed"
    assert "char-video4linux rw" in values(cam, "DeviceAllow")


def test_host_targets_cover_the_lab_split():
    def wants(name):
        return set(one(UNITS / name, "Wants", "Unit").split())
    a, b = wants("pts-rig-host-a.target"), wants("pts-rig-host-b.target")
    assert {f"pts-rig@{s}.service" for s in ("camera", "controller", "recorder")} | {"pts-rig-router.service"} <= a
    assert {"pts-rig@servo.service", "pts-rig@target.service"} <= b
    assert not (a & b) - {"pts-rig.target"}
    for name in ("pts-rig-host-a.target", "pts-rig-host-b.target"):
        assert one(UNITS / name, "WantedBy", "Install") == "multi-user.target"
        assert one(UNITS / name, "PropagatesStopTo", "Unit") == "pts-rig.target"


# -- systemd-analyze ------------------------------------------------------------------------------

def staged_units(tmp: Path) -> Path:
    """A copy of deploy/systemd whose ExecStart programs exist.

    `systemd-analyze verify` fails on an ExecStart binary that does not exist, and /opt/pts-rig is
    not installed here: the copy points ExecStart at stand-in scripts in tmp. Nothing else changes,
    so every other line of the shipped units is what gets verified. Template instances
    (pts-rig@controller.service) and drop-ins (pts-rig@camera.service.d/) are found by verify in the
    directory of the named unit, as systemd would find them in /etc/systemd/system.
    """
    bindir = tmp / "bin"
    bindir.mkdir()
    for prog in ("rig", "python"):
        p = bindir / prog
        p.write_text("#!/bin/sh\nexit 0\n")
        p.chmod(0o755)
    units = tmp / "units"
    shutil.copytree(UNITS, units)
    for f in units.rglob("*"):
        if f.is_file():
            f.write_text(f.read_text().replace(VENV_BIN, f"{bindir}/"))
    return units


def analyze(*args: str, timeout: float = 30) -> subprocess.CompletedProcess:
    env = dict(os.environ, SYSTEMD_LOG_LEVEL="notice", SYSTEMD_PAGER="", LC_ALL="C")
    return subprocess.run(["systemd-analyze", *args], capture_output=True, text=True, timeout=timeout, env=env)


def all_units(units: Path) -> list[str]:
    names = [f"pts-rig@{s}.service" for s in SERVICES]
    names += ["pts-rig-router.service", "pts-rig.target", "pts-rig-host-a.target", "pts-rig-host-b.target"]
    return [str(units / n) for n in names]


@needs_analyze
def test_systemd_analyze_verify_is_silent(tmp_path):
    units = staged_units(tmp_path)
    r = analyze("verify", "--man=no", *all_units(units))
    # verify exits 0 on unknown keys and bad values and only prints them: any output is a failure.
    assert r.returncode == 0 and not (r.stdout + r.stderr).strip(), r.stdout + r.stderr


@needs_analyze
def test_verify_check_would_catch_a_typo(tmp_path):
    # The reason the check above is on output, not on the exit status (measured with systemd 252).
    units = staged_units(tmp_path)
    tpl = units / "pts-rig@.service"
    tpl.write_text(tpl.read_text().replace("WatchdogSec=", "WatchdogSecs="))
    r = analyze("verify", "--man=no", str(units / "pts-rig@controller.service"))
    assert "WatchdogSecs" in r.stdout + r.stderr


@needs_analyze
@pytest.mark.parametrize("name", ["pts-rig@controller.service", "pts-rig@camera.service",
                                  "pts-rig@servo.service", "pts-rig-router.service"])
def test_security_exposure(tmp_path, name):
    units = staged_units(tmp_path)
    r = analyze("security", "--offline=yes", "--no-pager", str(units / name))
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", r.stdout + r.stderr)
    assert m, r.stdout + r.stderr
    # 0 = fully locked down, 10 = unprotected; the shipped units score 1.4-1.8 (systemd 252).
    assert float(m[1]) <= 2.5, r.stdout


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None, reason="systemd-sysusers not installed")
def test_sysusers_creates_every_unit_user(tmp_path):
    (tmp_path / "etc").mkdir()
    conf = (DEPLOY / "sysusers.d" / "pts-rig.conf").read_text()
    r = subprocess.run(["systemd-sysusers", f"--root={tmp_path}", "-"], input=conf, capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    passwd = {line.split(":")[0]: line.split(":") for line in (tmp_path / "etc/passwd").read_text().splitlines()}
    gid = next(line.split(":")[2] for line in (tmp_path / "etc/group").read_text().splitlines()
               if line.startswith("pts-rig:"))
    users = [one(TEMPLATE, "User").replace("%i", s) for s in SERVICES]
    users.append(one(UNITS / "pts-rig-router.service", "User"))
    for user in users:
        assert user in passwd, user
        assert passwd[user][3] == gid and passwd[user][6].endswith("nologin")


# -- certificates ---------------------------------------------------------------------------------

needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
MAKE_CERTS = DEPLOY / "tls" / "make-certs.sh"


def make_certs(out: Path, *names: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(MAKE_CERTS), str(out), *names], capture_output=True, text=True, timeout=60)


@needs_openssl
def test_make_certs_sans_and_chain(tmp_path):
    out = tmp_path / "tls"
    r = make_certs(out, "rig-a.lab.example", "192.0.2.10")
    assert r.returncode == 0, r.stderr
    for leaf, usage in (("router", "TLS Web Server Authentication"), ("client", "TLS Web Client Authentication")):
        text = subprocess.run(["openssl", "x509", "-in", str(out / f"{leaf}.crt"), "-noout", "-text"],
                              capture_output=True, text=True, check=True, timeout=10).stdout
        san = re.search(r"Subject Alternative Name:.*\n\s*(.+)", text)[1]
        assert {s.strip() for s in san.split(",")} == {"DNS:localhost", "IP Address:127.0.0.1",
                                                       "DNS:rig-a.lab.example", "IP Address:192.0.2.10"}
        assert usage in text and "CA:FALSE" in text
    v = subprocess.run(["openssl", "verify", "-CAfile", str(out / "ca.crt"), str(out / "router.crt")],
                       capture_output=True, text=True, timeout=10)
    assert v.returncode == 0, v.stdout + v.stderr
    for key in out.glob("*.key"):
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, key
    # never overwrites an existing CA
    again = make_certs(out)
    assert again.returncode != 0 and "refusing" in again.stderr


@needs_openssl
def test_make_certs_refuses_the_repo():
    target = ROOT / "deploy" / "tls" / "should-not-exist"
    r = make_certs(target)
    assert r.returncode != 0 and "git work tree" in r.stderr
    assert not target.exists()


@needs_openssl
def test_make_certs_rejects_junk_names(tmp_path):
    r = make_certs(tmp_path / "tls", "bad name;rm")
    assert r.returncode != 0 and not (tmp_path / "tls" / "ca.key").exists()


# -- no secrets in git ----------------------------------------------------------------------------

def _git(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, timeout=30)


@pytest.mark.skipif(shutil.which("git") is None or _git("rev-parse").returncode != 0,
                    reason="git not installed, or not a git checkout")
def test_no_private_key_in_git():
    tracked = _git("ls-files", "deploy").stdout.split()
    assert not [f for f in tracked if re.search(r"\.(key|pem|crt|p12|pfx)$", f)], tracked
    # files not yet added must be ignored too, or they would be committed by `git add deploy`
    for name in ("deploy/tls/router.key", "deploy/tls/ca.pem", "deploy/tls/ca.crt"):
        assert _git("check-ignore", "-q", name).returncode == 0, f"{name} is not git-ignored"
    # and no file under deploy/ holds key material, whatever its name
    for f in DEPLOY.rglob("*"):
        if f.is_file():
            assert "PRIVATE KEY-----" not in f.read_text(errors="replace"), f
