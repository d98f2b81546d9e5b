"""Test certificates made with the openssl CLI (tests/test_security.py, tests/test_netns.py)."""

from __future__ import annotations

import subprocess
from pathlib import Path

from services.common.secure import REMOTE_ROLES

OPERATOR_CN = REMOTE_ROLES["operator"].cert_cn
MONITOR_CN = REMOTE_ROLES["monitor"].cert_cn


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_certs(root: Path, robot_ips: tuple[str, ...] = ("127.0.0.1",)) -> Path:
    """``root/certs``: ca, rogue-ca and the robot-host, operator, monitor and rogue leaf
    certificates (rogue: the operator's name, signed by another CA); the robot host's
    certificate names ``robot_ips``."""
    certs = root / "certs"
    certs.mkdir()
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    for name, cn in (("ca", "swervenav test CA"), ("rogue-ca", "rogue CA")):
        _openssl("req", "-x509", *ec, "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2",
                 "-subj", f"/CN={cn}", cwd=certs)
    for name, cn, ca in (("robot-host", "robot-host", "ca"), ("operator", OPERATOR_CN, "ca"),
                         ("monitor", MONITOR_CN, "ca"), ("rogue", OPERATOR_CN, "rogue-ca")):
        _openssl("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}", cwd=certs)
        ips = ",".join(f"IP:{ip}" for ip in robot_ips)
        (certs / f"{name}.ext").write_text(f"subjectAltName=DNS:localhost,{ips},DNS:{cn}\n"
                                           "basicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth,clientAuth\n")
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
                 "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext", cwd=certs)
    return certs
