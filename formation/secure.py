"""The ``formation launch --secure`` profile (issue 13): per-run credentials.

The launcher makes, for one run only,

* a CA (EC P-256, valid 2 days) whose private key never leaves the launcher's memory:
  nobody can mint a further certificate of this run, not even from the files on disk;
* one certificate + key per process, the certificate's Common Name being the identity the
  router's ACL knows (``protocol.zenoh_config.acl_dict``): ``robot-<id>``, ``plant``,
  ``launcher``, and ``router`` for the router itself (no ACL subject: it is the one that
  enforces).  subjectAltName 127.0.0.1 / localhost (clients verify the router's name),
  extendedKeyUsage serverAuth + clientAuth;

all in a fresh directory (``tempfile.mkdtemp``, mode 0700, every file 0600) that
:meth:`RunPki.remove` deletes at the end of the run.  The router listens on
``tls/127.0.0.1:<port>`` only, requires client certificates of this CA (mTLS), and
enforces the ACL: default deny; robot N may put / delete only on
``formation/<team>/robot/N/**`` and hold only the token ``alive/robot/N``; the plant only
``world/**`` and ``alive/plant``; the launcher (and the live view in its session) only
reads.  Every process is a Zenoh *client* of that router (no peer links that would bypass
it).  A process without a certificate of this run fails the TLS handshake; one with
another process's certificate is denied every put outside that process's keys.

The deployment guide (docs/deploy.md) runs the same profile with the CA held by the
operator instead of generated here.
"""
from __future__ import annotations

import datetime as _dt
import ipaddress
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

ROUTER_CN = "router"
LAUNCHER_CN = "launcher"
VALIDITY = _dt.timedelta(days=2)
CLOCK_SKEW = _dt.timedelta(minutes=5)      # not_before this much in the past


class SecureProfileError(Exception):
    """The secure profile cannot be set up (one line for the user)."""


def _crypto():
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:
        raise SecureProfileError(
            "--secure needs the 'cryptography' package (pip install 'cryptography>=41'; it is "
            "a dependency of this project: pip install -e .)") from None
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def check_available() -> None:
    """Raise SecureProfileError when the credentials cannot be made here."""
    _crypto()


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


@dataclass
class RunPki:
    """The files of one run's credentials (see the module docstring)."""

    dir: Path
    ca: Path
    certs: dict[str, tuple[Path, Path]] = field(default_factory=dict)   # cn -> (cert, key)

    def tls(self, cn: str):
        from protocol.zenoh_config import TlsFiles
        cert, key = self.certs[cn]
        return TlsFiles(ca=self.ca, cert=cert, key=key)

    def args(self, cn: str) -> list[str]:
        """The options of ``formation robot`` / ``formation plant`` for identity ``cn``."""
        cert, key = self.certs[cn]
        return ["--zenoh-mode", "client", "--zenoh-ca", str(self.ca),
                "--zenoh-cert", str(cert), "--zenoh-key", str(key)]

    def remove(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


def make_run_pki(names: Iterable[str], directory: str | Path | None = None) -> RunPki:
    """A fresh CA and one certificate per name (CN = name) in ``directory`` (default: a new
    private temp dir).  Names must be unique and non-empty."""
    x509, hashes, serialization, ec, EKU, NameOID = _crypto()
    names = list(names)
    if len(set(names)) != len(names) or not all(names):
        raise ValueError(f"identities must be unique and non-empty: {names}")
    if directory is None:
        d = Path(tempfile.mkdtemp(prefix="formation-pki-"))        # mode 0700
    else:
        d = Path(directory)
        d.mkdir(mode=0o700, parents=True, exist_ok=False)
    try:
        now = _dt.datetime.now(_dt.timezone.utc)
        ca_key, ca_name, ca_ski, ca_cert = _make_ca(now)
        pem = serialization.Encoding.PEM
        ca_path = d / "ca.pem"
        _write_private(ca_path, ca_cert.public_bytes(pem))
        pki = RunPki(dir=d, ca=ca_path)
        for cn in names:
            key, cert = _make_cert(cn, now, ca_key, ca_name, ca_ski)
            safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in cn)
            cert_path, key_path = d / f"{safe}.pem", d / f"{safe}.key"
            _write_private(cert_path, cert.public_bytes(pem))
            _write_private(key_path, key.private_bytes(
                pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
            pki.certs[cn] = (cert_path, key_path)
        return pki
    except BaseException:
        shutil.rmtree(d, ignore_errors=True)
        raise


def _make_ca(now):
    """The run's CA: (key, name, subject key identifier, self-signed certificate)."""
    x509, hashes, serialization, ec, EKU, NameOID = _crypto()
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"formation-run-ca-{os.getpid()}")])
    ca_ski = x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key())
    ca_cert = (x509.CertificateBuilder()
               .subject_name(ca_name).issuer_name(ca_name)
               .public_key(ca_key.public_key())
               .serial_number(x509.random_serial_number())
               .not_valid_before(now - CLOCK_SKEW).not_valid_after(now + VALIDITY)
               .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                            key_encipherment=False, data_encipherment=False,
                                            key_agreement=False, key_cert_sign=True,
                                            crl_sign=True, encipher_only=False,
                                            decipher_only=False), critical=True)
               .add_extension(ca_ski, critical=False)
               .sign(ca_key, hashes.SHA256()))
    return ca_key, ca_name, ca_ski, ca_cert


def _make_cert(cn: str, now, ca_key, ca_name, ca_ski):
    """(key, certificate) of identity ``cn``, signed by the run's CA: server and client
    auth, for 127.0.0.1 / localhost."""
    x509, hashes, serialization, ec, EKU, NameOID = _crypto()
    san = x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
                                       x509.DNSName("localhost")])
    aki = x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski)
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - CLOCK_SKEW).not_valid_after(now + VALIDITY)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([EKU.SERVER_AUTH, EKU.CLIENT_AUTH]),
                           critical=False)
            .add_extension(san, critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                           critical=False)
            .add_extension(aki, critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


def identities(robot_ids: Iterable[int]) -> list[str]:
    """Every certificate a launch needs: router, launcher, plant, one per robot."""
    from protocol.zenoh_config import PLANT_CN, robot_cn
    return [ROUTER_CN, LAUNCHER_CN, PLANT_CN, *(robot_cn(r) for r in robot_ids)]


def write_router_config(pki: RunPki, endpoint: str, team: str, robot_ids: Iterable[int]) -> Path:
    """The router's complete config (mTLS on ``endpoint``, the run's ACL) as a JSON5 file in
    the credentials directory; ``python -m protocol.zenoh_config router --config`` runs it."""
    from protocol.zenoh_config import secure_router_dict
    doc = secure_router_dict([endpoint], pki.tls(ROUTER_CN), team, list(robot_ids),
                             observers=(LAUNCHER_CN,))
    path = pki.dir / "router.json5"
    _write_private(path, (json.dumps(doc, indent=2) + "\n").encode())
    return path


def client_config(pki: RunPki, cn: str, endpoint: str):
    """The Zenoh config of identity ``cn`` (client of the run's router)."""
    from protocol.zenoh_config import secure_client_config
    return secure_client_config([endpoint], pki.tls(cn))


def first_line(e: BaseException) -> str:
    text = str(e).strip()
    return (text.splitlines()[0] if text else type(e).__name__)[:300]


def log_hint(log_path: Path) -> str:
    """``" (router log: <its last meaningful line>)"`` or ""."""
    try:
        lines = [ln.strip() for ln in Path(log_path).read_text(errors="replace").splitlines()
                 if ln.strip()]
    except OSError:
        return ""
    for ln in [*(ln for ln in reversed(lines) if "error" in ln.lower()), *lines[-1:]]:
        return f" (router log {log_path}: {ln.split(' at /')[0][:300]})"   # no Rust location
    return ""
