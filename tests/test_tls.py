"""TLS and passwords on loopback: `bdcouple certs`' files, links configured from them, refusals.

The multi-host run with mutual TLS is tests/test_multihost.py (c); here the parts, in-process.
"""
from __future__ import annotations

import os
import stat

import pytest

pytest.importorskip("cryptography")

from cryptography import x509  # noqa: E402
from cryptography.hazmat.primitives.asymmetric import ec  # noqa: E402

from common.errors import BdcoupleError, TransportError  # noqa: E402
from common.transport.certs import NAMES, ROLES, make_certificates  # noqa: E402
from common.transport.links import Links, certificate_files, from_options, read_secret  # noqa: E402
from common.transport.session import Router, Transport, free_tcp_port  # noqa: E402


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("certs")
    make_certificates(folder, {"router": ["198.51.100.14", "router.example"]})
    return folder


def test_every_certificate_is_signed_by_the_ca_and_names_its_hosts(certs):
    ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name in NAMES:
        cert = x509.load_pem_x509_certificate((certs / f"{name}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)  # raises if not signed by the CA
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        dns = set(san.get_values_for_type(x509.DNSName))
        ips = {str(a) for a in san.get_values_for_type(x509.IPAddress)}
        assert {name, "localhost"} <= dns and "127.0.0.1" in ips
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    router = x509.load_pem_x509_certificate((certs / "router.pem").read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "198.51.100.14" in {str(a) for a in san.get_values_for_type(x509.IPAddress)}
    assert "router.example" in san.get_values_for_type(x509.DNSName)
    from cryptography.hazmat.primitives import serialization

    key = serialization.load_pem_private_key((certs / "dem.key").read_bytes(), None)
    assert isinstance(key, ec.EllipticCurvePrivateKey)
    dem = x509.load_pem_x509_certificate((certs / "dem.pem").read_bytes())
    assert dem.public_key().public_numbers() == key.public_key().public_numbers()  # the pair matches


def test_keys_and_passwords_are_for_their_owner_alone(certs):
    for path in certs.iterdir():
        private = path.suffix in (".key", ".password") or path.name == "users.txt"
        assert (stat.S_IMODE(path.stat().st_mode) & 0o077 == 0) == private, path
    users = dict(line.split(":", 1) for line in (certs / "users.txt").read_text().split())
    assert set(users) == set(ROLES)
    assert all(users[r] == read_secret(certs / f"{r}.password") and len(users[r]) >= 24 for r in ROLES)
    with pytest.raises(BdcoupleError, match="already holds a CA"):
        make_certificates(certs)


def test_a_password_file_others_can_read_is_refused_and_never_quoted(tmp_path):
    f = tmp_path / "pw"
    f.write_text("hunter2-secret\n")
    os.chmod(f, 0o644)
    with pytest.raises(TransportError, match="readable by its owner alone") as err:
        read_secret(f)
    assert "hunter2" not in str(err.value)
    os.chmod(f, 0o600)
    links = from_options("dem", "client", 5.0, password_file=str(f))
    assert links.user == "dem" and links.password == "hunter2-secret"
    assert "hunter2" not in repr(links)
    with pytest.raises(TransportError, match="client"):
        from_options("dem", "peer", 5.0, password_file=str(f))


def test_tls_wants_tls_endpoints_and_plain_links_refuse_them(certs):
    tls = Links(**certificate_files(certs, "dem"))
    with pytest.raises(TransportError, match="every endpoint is tls/"):
        Transport("t", "dem", connect=["tcp/127.0.0.1:1"], links=tls)
    with pytest.raises(TransportError, match="need the certificates"):
        Transport("t", "dem", connect=["tls/127.0.0.1:1"])
    with pytest.raises(TransportError, match="no cnem.pem"):
        os.rename(certs / "cnem.pem", certs / "cnem.pem.away")
        try:
            certificate_files(certs, "cnem")
        finally:
            os.rename(certs / "cnem.pem.away", certs / "cnem.pem")


def _client(certs, role, endpoint, password=None, folder=None):
    return Links(mode="client", connect_timeout=3.0, tls_mutual=True, user=role,
                 password=password if password is not None else read_secret(certs / f"{role}.password"),
                 **certificate_files(folder or certs, role))


def test_clients_with_certificates_and_passwords_meet_through_the_router_and_others_do_not(certs, tmp_path):
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    strange = tmp_path / "strange"
    make_certificates(strange)
    with Router(listen=[ep], tls=certificate_files(certs, "router"), mutual=True, users=str(certs / "users.txt")):
        with Transport("tls1", "interface", connect=[ep], subscribe=["x"], links=_client(certs, "interface", ep)) as a, \
                Transport("tls1", "dem", connect=[ep], links=_client(certs, "dem", ep)) as b:
            a.wait_for(["dem"], timeout=10)
            b.wait_for(["interface"], timeout=10)
            b.publish("x", {"v": 2.5})
            assert a.recv("x", timeout=10) == {"v": 2.5}
            with pytest.raises(TransportError, match="cannot open zenoh session") as err:
                Transport("tls1", "cnem", connect=[ep], links=_client(certs, "cnem", ep, password="guess"))
            assert "guess" not in str(err.value)
            with pytest.raises(TransportError, match="cannot open zenoh session"):  # another CA's certificate
                Transport("tls1", "cnem", connect=[ep], links=_client(certs, "cnem", ep, folder=strange))
            assert a.alive() == {"interface", "dem"}
