"""TLS pinned to the run's own certificate: the driver trusts that one and no other."""

from __future__ import annotations

import dataclasses
import datetime as dt
from collections.abc import Iterator
from pathlib import Path

import grpc
import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from grpc_health.v1 import health_pb2, health_pb2_grpc

from minions.backend import BackendContext, LaunchSpec
from minions.client import open_channel, wait_serving
from minions.errors import ConfigError, LaunchError
from minions.placement import Credentials, Ready, wait_ready
from minions.runtime.settings import RuntimeSettings
from minions.testing.backend_contract import (
    BackendContract,
    contract_certificate,
    contract_credentials,
    contract_spec,
    start,
    tiny_sample,
)
from minions.tls import SERVER_NAME, make_run_certificate, pinned_root
from minions_local import LocalBackend


class PublicLocalBackend(LocalBackend):
    """The local backend declared as serving public addresses: the core (and the contract)
    then sends its functions the run certificate's key and pins that certificate."""

    serves_public = True


def tls_backend(tmp_path: Path, run_id: str = "tls-run") -> PublicLocalBackend:
    return PublicLocalBackend(BackendContext(runs_root=tmp_path / "runs", run_id=run_id))


class TestLocalContractOverTLS(BackendContract):
    """The whole contract again, every call over TLS pinned to the run certificate."""

    @pytest.fixture
    def backend(self, tmp_path: Path) -> Iterator[LocalBackend]:
        backend = tls_backend(tmp_path)
        assert contract_credentials(backend).tls_cert == contract_certificate().cert_pem
        yield backend
        backend.stop(backend.find(None))

    @pytest.fixture
    def broken_spec(self, backend: LocalBackend) -> LaunchSpec:
        return contract_spec(backend, MINIONS_IDLE_LIMIT_S="not-a-number")


@pytest.fixture
def tls_runtime(tmp_path: Path) -> Iterator[Ready]:
    backend = tls_backend(tmp_path)
    spec = contract_spec(backend)
    assert spec.secrets["MINIONS_TLS_CERT"] == contract_certificate().cert_pem.decode()
    try:
        [ready] = start(backend, [spec])
        yield ready
    finally:
        backend.stop(backend.find(None))


def auth(token: str) -> tuple[tuple[str, str], ...]:
    return (("authorization", f"Bearer {token}"),)


def health_code(channel: grpc.Channel, token: str) -> grpc.StatusCode:
    """The status of one health check over `channel` (OK when it answered SERVING)."""
    try:
        reply = health_pb2_grpc.HealthStub(channel).Check(
            health_pb2.HealthCheckRequest(), timeout=3.0, metadata=auth(token))
    except grpc.RpcError as exc:
        return exc.code()
    assert reply.status == health_pb2.HealthCheckResponse.SERVING
    return grpc.StatusCode.OK


def raw_tls_channel(address: str, root_pem: bytes) -> grpc.Channel:
    """A TLS channel trusting `root_pem` as given, without open_channel's check of its shape."""
    return grpc.secure_channel(address, grpc.ssl_channel_credentials(root_certificates=root_pem),
                               options=[("grpc.ssl_target_name_override", SERVER_NAME)])


def certificate(subject: x509.Name, issuer: x509.Name, public_key: ec.EllipticCurvePublicKey,
                signer: ec.EllipticCurvePrivateKey, ca: bool, key_cert_sign: bool | None
                ) -> bytes:
    """A PEM certificate for SERVER_NAME; key_cert_sign None: no key usage extension at all."""
    now = dt.datetime.now(dt.UTC)
    builder = (
        x509.CertificateBuilder().subject_name(subject).issuer_name(issuer)
        .public_key(public_key).serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(hours=1))
        .add_extension(x509.SubjectAlternativeName([x509.DNSName(SERVER_NAME)]), critical=False)
        .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None),
                       critical=True)
    )
    if key_cert_sign is not None:
        builder = builder.add_extension(
            x509.KeyUsage(True, False, False, False, False, key_cert_sign, False, False, False),
            critical=True)
    return builder.sign(signer, hashes.SHA256()).public_bytes(serialization.Encoding.PEM)


def run_key_and_subject() -> tuple[ec.EllipticCurvePrivateKey, x509.Name]:
    run = contract_certificate()
    key = serialization.load_pem_private_key(run.key_pem, None)
    assert isinstance(key, ec.EllipticCurvePrivateKey)
    return key, x509.load_pem_x509_certificate(run.cert_pem).subject


def test_run_certificate_is_a_self_signed_end_entity() -> None:
    run = make_run_certificate("run-1234", 600)
    cert = x509.load_pem_x509_certificate(run.cert_pem)
    ext = cert.extensions
    constraints = ext.get_extension_for_class(x509.BasicConstraints)
    assert constraints.critical and constraints.value.ca is False
    usage = ext.get_extension_for_class(x509.KeyUsage)
    assert usage.critical and usage.value.digital_signature
    assert not (usage.value.key_cert_sign or usage.value.crl_sign
                or usage.value.key_encipherment or usage.value.content_commitment)
    assert list(ext.get_extension_for_class(x509.ExtendedKeyUsage).value) \
        == [ExtendedKeyUsageOID.SERVER_AUTH]
    names = ext.get_extension_for_class(x509.SubjectAlternativeName).value
    assert names.get_values_for_type(x509.DNSName) == [SERVER_NAME]
    assert cert.subject == cert.issuer
    assert cert.subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME)[0].value \
        == "run-1234"
    cert.verify_directly_issued_by(cert)          # signed by its own key
    key = serialization.load_pem_private_key(run.key_pem, None)
    assert key.public_key() == cert.public_key()
    assert cert.not_valid_after_utc - dt.datetime.now(dt.UTC) > dt.timedelta(seconds=600)
    assert pinned_root(run.cert_pem) == run.cert_pem
    assert set(run.secrets()) == {"MINIONS_TLS_CERT", "MINIONS_TLS_KEY"}


def test_a_root_that_could_sign_is_refused_before_any_channel_opens() -> None:
    key, subject = run_key_and_subject()
    run_pem = contract_certificate().cert_pem
    signers = {
        "CA:TRUE (the old run certificate)": certificate(subject, subject, key.public_key(), key,
                                                         ca=True, key_cert_sign=None),
        "CA:FALSE with keyCertSign": certificate(subject, subject, key.public_key(), key,
                                                 ca=False, key_cert_sign=True),
        "no key usage": certificate(subject, subject, key.public_key(), key, ca=False,
                                    key_cert_sign=None),
    }
    for case, pem in signers.items():
        with pytest.raises(ConfigError, match="tls_cert"):
            pinned_root(pem)
        with pytest.raises(ConfigError, match="tls_cert"):
            open_channel("127.0.0.1:1", pem)
        assert case
    with pytest.raises(ConfigError, match="2 certificates"):
        pinned_root(run_pem + make_run_certificate("other", 60).cert_pem)
    with pytest.raises(ConfigError, match="not a PEM"):
        pinned_root(b"not a certificate")


def test_run_certificate_works_and_another_run_or_plaintext_does_not(
        tls_runtime: Ready, runtime: Ready, token: str) -> None:
    assert tls_runtime.address and runtime.address
    run_pem = contract_certificate().cert_pem
    with open_channel(tls_runtime.address, run_pem) as channel:
        assert health_code(channel, token) == grpc.StatusCode.OK
    assert tiny_sample(tls_runtime, Credentials(token, run_pem)) == 16
    stranger = make_run_certificate("another-run", 600)
    with pytest.raises(LaunchError, match="did not answer"):
        wait_serving(tls_runtime.address, token, 1.5, tls_cert=stranger.cert_pem)
    with open_channel(tls_runtime.address) as channel:      # plaintext to a TLS function
        assert health_code(channel, token) == grpc.StatusCode.UNAVAILABLE
    with open_channel(runtime.address, run_pem) as channel:  # TLS to a plaintext server
        assert health_code(channel, token) == grpc.StatusCode.UNAVAILABLE
    with open_channel(runtime.address) as channel:           # (which does serve plaintext)
        assert health_code(channel, token) == grpc.StatusCode.OK


def test_another_certificate_signed_by_the_run_key_is_refused(
        tmp_path: Path, token: str) -> None:
    """Whoever holds the run key (every function does) cannot mint a second accepted one."""
    key, subject = run_key_and_subject()
    impostor_key = ec.generate_private_key(ec.SECP256R1())
    impostor_pem = certificate(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, SERVER_NAME)]),
                               subject, impostor_key.public_key(), key, ca=False,
                               key_cert_sign=False)
    x509.load_pem_x509_certificate(impostor_pem).verify_directly_issued_by(
        x509.load_pem_x509_certificate(contract_certificate().cert_pem))
    impostor = tls_backend(tmp_path, "impostor-run")
    impostor_settings = RuntimeSettings(
        token=token, run_id="impostor-run", role="actor", tls_cert=impostor_pem.decode(),
        tls_key=impostor_key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption()).decode())
    spec = dataclasses.replace(contract_spec(impostor), secrets=impostor_settings.secrets())
    handles = impostor.place([spec])
    try:
        [instance] = wait_ready(impostor, handles, 60.0,   # it serves, under its own name
                                Credentials(token, impostor_pem))
        assert isinstance(instance, Ready), instance
        with pytest.raises(LaunchError, match="did not answer"):
            wait_serving(instance.address, token, 1.5, tls_cert=contract_certificate().cert_pem)
        with open_channel(instance.address, contract_certificate().cert_pem) as channel:
            assert health_code(channel, token) == grpc.StatusCode.UNAVAILABLE
        # The same impostor passes under a run certificate that may sign: what the pin stops.
        old_design = certificate(subject, subject, key.public_key(), key, ca=True,
                                 key_cert_sign=None)
        with raw_tls_channel(instance.address, old_design) as channel:
            assert health_code(channel, token) == grpc.StatusCode.OK
    finally:
        impostor.stop(impostor.find(None))


def test_half_configured_tls_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="MINIONS_TLS_KEY"):
        RuntimeSettings.from_env({"MINIONS_TOKEN": "x" * 32, "MINIONS_TLS_CERT": "pem"})
