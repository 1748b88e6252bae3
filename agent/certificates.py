"""TLS certificates of a run: one certificate authority made for the run, and one
certificate per router it signs, for the links that leave a host (Zenoh's ``tls/`` links).

A router's certificate names the router in its common name (``router-a``; the access rules
match another router by it, :func:`protocol.access.router_rules`) and lists the names and
addresses others reach it by in its subject alternative names. Both ends of a link between
routers show a certificate of the run's authority (mutual TLS); a client checks the router's
against the authority and proves who it is with its user name and password, over the
encrypted link.

Keys are ECDSA P-256, certificates valid for ``days`` (default 7: a run's, not a
deployment's); the authority's private key is used once, to sign, and never written. Every
file is mode 0600 (:func:`agent.atomic.write_private`).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from agent.atomic import write_private

CA_FILE = "ca.pem"


@dataclass(frozen=True)
class TlsFiles:
    """What one session needs for TLS links: the run's authority (to check the other end),
    and, for a router, its own certificate and key (None for a client)."""

    ca: Path
    cert: Path | None = None
    key: Path | None = None

    def __post_init__(self) -> None:
        if (self.cert is None) != (self.key is None):
            raise ValueError("TlsFiles: cert and key go together (both or neither)")


def _name(common_name: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _san(hosts: Sequence[str]):
    from cryptography import x509

    out: list[x509.GeneralName] = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(out)


def make(folder: Path, routers: dict[str, Sequence[str]], *, days: int = 7) -> dict[str, TlsFiles]:
    """A fresh authority and one certificate per router in ``folder``.

    ``routers`` maps each router's common name to the host names and addresses it is
    reached by (its subject alternative names). Writes ``ca.pem``, ``<name>.pem`` and
    ``<name>.key`` (mode 0600) and returns each router's :class:`TlsFiles`.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    if days < 1:
        raise ValueError(f"days: must be at least 1, got {days}")
    now = dt.datetime.now(dt.UTC) - dt.timedelta(minutes=5)  # clocks of containers drift
    until = now + dt.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = _name("gbp-swarm run authority")
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now)
        .not_valid_after(until)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(ca_key, hashes.SHA256())
    )
    folder.mkdir(parents=True, exist_ok=True)
    ca_path = folder / CA_FILE
    write_private(ca_path, ca.public_bytes(serialization.Encoding.PEM).decode())
    out: dict[str, TlsFiles] = {}
    for cn, hosts in routers.items():
        if not hosts:
            raise ValueError(f"routers[{cn!r}]: give at least one host name or address")
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(_name(cn))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now)
            .not_valid_after(until)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(_san(hosts), critical=False)
            .add_extension(
                x509.ExtendedKeyUsage(
                    [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                ),
                critical=False,
            )
            .sign(ca_key, hashes.SHA256())
        )
        cert_path, key_path = folder / f"{cn}.pem", folder / f"{cn}.key"
        write_private(cert_path, cert.public_bytes(serialization.Encoding.PEM).decode())
        write_private(
            key_path,
            key.private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.PKCS8,
                serialization.NoEncryption(),
            ).decode(),
        )
        out[cn] = TlsFiles(ca_path, cert_path, key_path)
    return out


def common_name(path: Path) -> str:
    """The common name of the certificate in ``path`` (PEM)."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    cert = x509.load_pem_x509_certificate(path.read_bytes())
    return str(cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)
