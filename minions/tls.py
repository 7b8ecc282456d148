"""A per-run TLS certificate that the driver pins: that one certificate, no other.

Cloud functions listen on public addresses. Each run makes its own key and a
self-signed certificate; the key travels to the functions only as a secret
(MINIONS_TLS_KEY), and the driver gives gRPC that certificate as its only
trust root, so a function of another run, or anyone in the middle, cannot
answer as one of ours.

A trust root pins a certificate only if it cannot vouch for another one, and
the run key is on every function: a root that could sign would let whoever
holds that key mint a second certificate the driver accepts. So the run
certificate is an end entity: CA:FALSE, key usage digitalSignature only,
extended key usage serverAuth. It is the key usage that does the work in
gRPC's BoringSSL (gRPC 1.85, checked by tests/test_tls.py): a root without
keyCertSign is never taken as the issuer of another certificate, while one
with CA:FALSE but keyCertSign (or no key usage at all) is, and so was the
CA:TRUE certificate minions used to make. The one certificate BoringSSL
then accepts is the root itself, byte for byte. `pinned_root` refuses, before
any channel opens, a certificate that does not have that shape, or a PEM
that holds more than one.

The driver cannot compare the peer's fingerprint itself (gRPC's Python
client exposes no peer certificate and no verify callback), so exactness
rests on the above. The name in the certificate is a fixed placeholder
(`SERVER_NAME`, which the driver checks): addresses change per instance,
and pinning the certificate is what gives the guarantee, not the name.
"""

from __future__ import annotations

import datetime as dt
import functools
from dataclasses import dataclass

from minions.errors import ConfigError

SERVER_NAME = "minions-function"
"""Subject alternative name of every run certificate (the client overrides the target name)."""


@dataclass(frozen=True)
class RunCertificate:
    cert_pem: bytes
    key_pem: bytes

    def secrets(self) -> dict[str, str]:
        """What a function needs to serve TLS, as secret environment variables."""
        return {"MINIONS_TLS_CERT": self.cert_pem.decode(),
                "MINIONS_TLS_KEY": self.key_pem.decode()}


def make_run_certificate(run_id: str, valid_for_s: float) -> RunCertificate:
    """A fresh P-256 key and a self-signed end-entity certificate for the run's lifetime."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, SERVER_NAME),
                      x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, run_id[:64])])
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name).issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(seconds=valid_for_s + 3600))
        .add_extension(x509.SubjectAlternativeName([x509.DNSName(SERVER_NAME)]), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                     key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, key_cert_sign=False, crl_sign=False,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .sign(key, hashes.SHA256())
    )
    return RunCertificate(
        cert_pem=cert.public_bytes(serialization.Encoding.PEM),
        key_pem=key.private_bytes(serialization.Encoding.PEM,
                                  serialization.PrivateFormat.PKCS8,
                                  serialization.NoEncryption()),
    )


@functools.lru_cache(maxsize=8)
def pinned_root(cert_pem: bytes) -> bytes:
    """`cert_pem` itself, once it is sure to pin exactly one certificate as a trust root.

    Raises ConfigError for a PEM that is not one end-entity certificate
    (several certificates, CA:TRUE, keyCertSign, or no key usage): as a root,
    such a PEM would accept certificates other than itself.
    """
    from cryptography import x509

    def refuse(problem: str) -> ConfigError:
        return ConfigError("tls_cert", problem,
                           "pass RunCertificate.cert_pem from make_run_certificate")

    try:
        certs = x509.load_pem_x509_certificates(cert_pem)
    except ValueError:
        raise refuse("is not a PEM certificate") from None
    if len(certs) != 1:
        raise refuse(f"holds {len(certs)} certificates, not one")
    [cert] = certs
    try:
        ca = cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        usage = cert.extensions.get_extension_for_class(x509.KeyUsage).value
    except x509.ExtensionNotFound:
        raise refuse("lacks basic constraints or key usage") from None
    if ca or usage.key_cert_sign:
        raise refuse("may sign other certificates (CA:TRUE or keyCertSign), "
                     "so it would not pin itself alone")
    return cert_pem
