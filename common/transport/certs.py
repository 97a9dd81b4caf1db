"""``bdcouple certs DIR``: a CA and the certificates and passwords of one deployment.

Made with the ``cryptography`` package (no hand-rolled crypto): an ECDSA P-256 CA (``ca.pem``,
``ca.key``) and, signed by it, a certificate and key for the router and each process
(``router.pem``/``.key``, ``interface``, ``dem``, ``cnem``), each valid as a TLS server and client
(mutual TLS) for the names ``<name>``, ``localhost``, 127.0.0.1 and the ``--host NAME=ADDR`` given
(the address the others dial: the router's, or the interface's between peers). Passwords: one per
process (``<role>.password``, the user being the role) and the router's dictionary ``users.txt``.

Every key and password file is created mode 0600; give each host only its own files and the CA
certificate (never ``ca.key``). Nothing secret is printed.
"""
from __future__ import annotations

import datetime
import ipaddress
import os
import secrets
from pathlib import Path

from common.errors import BdcoupleError

__all__ = ["make_certificates", "NAMES", "ROLES"]

ROLES = ("interface", "dem", "cnem")
NAMES = ("router", *ROLES)
VALID_DAYS = 825  # what TLS clients accept for a server certificate at most (CA/Browser Forum)


def _write(path: Path, data: bytes, private: bool) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    try:
        os.fchmod(fd, 0o600 if private else 0o644)
        os.write(fd, data)
    finally:
        os.close(fd)


def _san(value: str):
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(value))
    except ValueError:
        return x509.DNSName(value)


def make_certificates(folder: str | os.PathLike, hosts: dict[str, list[str]] | None = None,
                      force: bool = False, days: int = VALID_DAYS) -> list[Path]:
    """Write the CA, the router's and the processes' certificates and keys, the passwords and the
    router's dictionary into ``folder``; ``hosts`` {name: [address or DNS name, ...]} adds names to a
    certificate. Refuses a folder that already holds a CA unless ``force``. Returns the files."""
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:  # pragma: no cover - a dependency of the package
        raise BdcoupleError("bdcouple certs needs the cryptography package (pip install cryptography)") from None
    hosts = hosts or {}
    unknown = sorted(set(hosts) - set(NAMES))
    if unknown:
        raise BdcoupleError(f"--host names one of {', '.join(NAMES)}, got {', '.join(unknown)}")
    folder = Path(folder)
    if (folder / "ca.pem").exists() and not force:
        raise BdcoupleError(f"{folder} already holds a CA (ca.pem): --force to replace every file")
    folder.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "bdcouple"),
                          x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def pem_key(key) -> bytes:
        return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())

    written: list[Path] = []

    def write(file: str, data: bytes, private: bool) -> None:
        _write(folder / file, data, private)
        written.append(folder / file)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(name("bdcouple CA")).issuer_name(name("bdcouple CA"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
          .sign(ca_key, hashes.SHA256()))
    write("ca.pem", ca.public_bytes(serialization.Encoding.PEM), private=False)
    write("ca.key", pem_key(ca_key), private=True)
    for who in NAMES:
        key = ec.generate_private_key(ec.SECP256R1())
        names = [who, "localhost", "127.0.0.1", *hosts.get(who, [])]
        cert = (x509.CertificateBuilder().subject_name(name(who)).issuer_name(ca.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.SubjectAlternativeName([_san(n) for n in dict.fromkeys(names)]), critical=False)
                .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                             content_commitment=False, key_encipherment=False, data_encipherment=False,
                                             key_agreement=False, encipher_only=False, decipher_only=False),
                               critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
                .sign(ca_key, hashes.SHA256()))
        write(f"{who}.pem", cert.public_bytes(serialization.Encoding.PEM), private=False)
        write(f"{who}.key", pem_key(key), private=True)
    passwords = {role: secrets.token_urlsafe(24) for role in ROLES}
    for role, password in passwords.items():
        write(f"{role}.password", (password + "\n").encode(), private=True)
    write("users.txt", "".join(f"{role}:{pw}\n" for role, pw in passwords.items()).encode(), private=True)
    return written


class CertsCommand:
    """``bdcouple certs``: registered in the CLI by name (see common.cli.main)."""

    HELP = "make a CA, the router's and the processes' certificates and passwords for a deployment"

    @staticmethod
    def add_arguments(p) -> None:
        p.add_argument("dir", type=Path, help="folder to write (ca.pem, <name>.pem/.key, <role>.password, users.txt)")
        p.add_argument("--host", action="append", default=[], metavar="NAME=ADDR",
                       help="an address or DNS name another process dials NAME at (router or interface), e.g. "
                            "router=198.51.100.14; repeatable")
        p.add_argument("--days", type=int, default=VALID_DAYS, help=f"validity (default {VALID_DAYS})")
        p.add_argument("--force", action="store_true", help="replace the files of a folder that holds a CA")

    @staticmethod
    def run(a) -> int:
        hosts: dict[str, list[str]] = {}
        for item in a.host:
            who, sep, addr = item.partition("=")
            if not sep or not addr:
                raise BdcoupleError(f"--host takes NAME=ADDR (e.g. router=198.51.100.14), got {item!r}")
            hosts.setdefault(who, []).append(addr)
        for path in make_certificates(a.dir, hosts, force=a.force, days=a.days):
            print(path)
        print(f"give each host ca.pem and its own <name>.pem, <name>.key (and <role>.password); the router "
              f"users.txt; keep ca.key off the hosts")
        return 0
