"""OPC UA addresses and security for the twin's clients and servers.

A server listens on 127.0.0.1 unless the user names another host; on any other address it requires a
certificate and its private key and offers only Basic256Sha256 with SignAndEncrypt (``server_security``),
and refuses to start without them. A client connects without security unless given a certificate and key
(``--opcua-cert``, ``--opcua-key``: then Basic256Sha256, SignAndEncrypt); a user name (``--opcua-user``) takes
its password from the environment variable ``PASSWORD_ENV``, never from the command line (where every process
of the machine could read it). A server given ``--opcua-user`` admits that user only (anonymous refused).

Which certificates are accepted: without ``--opcua-trust``, any (a server admits every client certificate, a
client every server certificate: the channel is encrypted, the user name and password are the access check).
With ``--opcua-trust DIR`` (needs ``--opcua-cert``/``--opcua-key``) the peer's certificate must be one of the
certificates in DIR, byte for byte (DER; each file of DIR is one PEM or DER certificate, or a PEM bundle): the
clients a server admits, the server a client connects to. A refused peer gets ``BadCertificateUntrusted``.
"""
from __future__ import annotations

import ipaddress
import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from ..inputs.data import DataError

DEFAULT_PORT = 4840
LOOPBACK = "127.0.0.1"
#: the environment variable holding the password of ``--opcua-user``
PASSWORD_ENV = "TWIN_OPCUA_PASSWORD"
SCHEME = "opc.tcp"

for _name in ("asyncua", "asyncio"):     # asyncua logs each reconnection attempt and its security set-up; the
    logging.getLogger(_name).setLevel(logging.CRITICAL)      # commands report what matters in their own words


@dataclass(frozen=True)
class Endpoint:
    """``opc.tcp://host:port/path``; ``named`` is whether the user named the host."""

    host: str
    port: int
    path: str = ""
    named: bool = True

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{SCHEME}://{host}:{self.port}{self.path}"

    @property
    def loopback(self) -> bool:
        if self.host == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False


def parse_endpoint(text: str, option: str, server: bool = False) -> Endpoint:
    """``opc.tcp://HOST:PORT[/PATH]``; a server also takes ``PORT`` or ``HOST:PORT`` (host default 127.0.0.1,
    port 4840). ValueError names the option."""
    from ..inputs.scenario import LIMITS

    text = (text or "").strip()
    if len(text) > 1024 or not text.isprintable():
        raise ValueError(f"{option}: not an OPC UA address (at most 1024 printable characters)")
    if server and "://" not in text:
        if text.isdigit():
            text = f"{SCHEME}://:{text}"
        else:
            text = f"{SCHEME}://{text}"
    parts = urlsplit(text)
    if parts.scheme != SCHEME:
        raise ValueError(f"{option}: {text!r} is not an {SCHEME}:// address (opc.tcp://HOST:PORT)")
    try:
        port = parts.port
    except ValueError:
        raise ValueError(f"{option}: {text!r}: the port must be a number in [1, 65535]") from None
    host = parts.hostname or ""
    named = bool(host)
    if not host:
        if not server:
            raise ValueError(f"{option}: {text!r} names no host (opc.tcp://HOST:PORT)")
        host = LOOPBACK
    if port is None:
        port = DEFAULT_PORT
    if (msg := LIMITS["opcua: port"].problem(port)):
        raise ValueError(f"{option}: port {msg}")
    if parts.username or parts.password:
        raise ValueError(f"{option}: give no user or password in the address (--opcua-user, and the password in "
                         f"${PASSWORD_ENV})")
    return Endpoint(host, int(port), parts.path.rstrip("/") if server else parts.path, named)


@dataclass(frozen=True)
class Security:
    """What a client or server uses: certificate and key files (both or neither), a user name (password from
    ``PASSWORD_ENV``), the certificates of its peers it trusts (DER bytes; None: any)."""

    cert: Path | None = None
    key: Path | None = None
    user: str | None = None
    password: str | None = None
    trusted: frozenset[bytes] | None = None

    @property
    def encrypted(self) -> bool:
        return self.cert is not None


def security_from(cert, key, user, environ=os.environ, *, trust=None) -> Security:
    """Check the files and the password before any connection; DataError names the option or the file."""
    if (cert is None) != (key is None):
        raise DataError("--opcua-cert and --opcua-key go together (the certificate and its private key)")
    if trust is not None and cert is None:
        raise DataError("--opcua-trust needs --opcua-cert and --opcua-key: certificates are checked on an encrypted "
                        "channel only (Basic256Sha256, SignAndEncrypt)")
    for option, p in (("--opcua-cert", cert), ("--opcua-key", key)):
        if p is not None and not Path(p).is_file():
            raise DataError(f"{option}: {p}: no such file")
    if cert is not None:
        _check_pair(Path(cert), Path(key))
    password = None
    if user is not None:
        if not (1 <= len(user) <= 256 and user.isprintable()):
            raise DataError("--opcua-user: a user name of 1 to 256 printable characters")
        password = environ.get(PASSWORD_ENV)
        if password is None:
            raise DataError(f"--opcua-user {user}: set its password in the environment variable {PASSWORD_ENV} "
                            f"(never on the command line)")
    trusted = None if trust is None else trusted_certificates(Path(trust))
    return Security(Path(cert) if cert else None, Path(key) if key else None, user, password, trusted)


def trusted_certificates(folder: Path) -> frozenset[bytes]:
    """The DER bytes of every certificate in ``folder`` (each regular file not starting with ``.``: one PEM or DER
    certificate, or a PEM bundle); DataError names the folder or the file that is not one. Bounded by
    ``LIMITS["opcua --opcua-trust: files"]`` and ``["… file"]`` (checked before a file is read)."""
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding

    from ..inputs.scenario import LIMITS

    if not folder.is_dir():
        raise DataError(f"--opcua-trust: {folder}: not a folder")
    files = sorted(p for p in folder.iterdir() if not p.name.startswith(".") and p.is_file())
    count, size = LIMITS["opcua --opcua-trust: files"], LIMITS["opcua --opcua-trust: file"]
    if not files:
        raise DataError(f"--opcua-trust: {folder}: no certificate in it")
    if len(files) > count.hi:
        raise DataError(f"--opcua-trust: {folder}: {len(files)} files, at most {count.hi:g}")
    der = set()
    for path in files:
        if path.stat().st_size > size.hi:
            raise DataError(f"--opcua-trust: {path}: {path.stat().st_size} bytes, at most {size.hi:g} for a "
                            f"certificate file")
        raw = path.read_bytes()
        try:
            certs = x509.load_pem_x509_certificates(raw) if b"-----BEGIN" in raw else \
                [x509.load_der_x509_certificate(raw)]
        except ValueError as exc:
            raise DataError(f"--opcua-trust: {path}: not an X.509 certificate ({exc})") from None
        der.update(c.public_bytes(Encoding.DER) for c in certs)
    return frozenset(der)


def _trust_check(trusted: frozenset[bytes], peer: str):
    """An asyncua certificate validator: the peer's certificate must be one of ``trusted`` (``peer``: "client" or
    "server", for the line a refusal prints)."""
    async def check(certificate, app_description) -> None:
        from asyncua import ua
        from asyncua.common.utils import ServiceError
        from cryptography.hazmat.primitives.serialization import Encoding

        if certificate.public_bytes(Encoding.DER) not in trusted:
            # said on stderr as it happens: a refused peer is an event the operator must see (the peer itself
            # is told BadCertificateUntrusted)
            print(f"twin: refused a {peer} certificate not in --opcua-trust: {certificate.subject.rfc4514_string()}",
                  file=sys.stderr, flush=True)
            raise ServiceError(ua.StatusCodes.BadCertificateUntrusted)
    return check


def _check_pair(cert: Path, key: Path) -> None:
    """The certificate (PEM or DER) and the RSA key (PEM or DER, unencrypted) load and belong together."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import rsa

    raw = cert.read_bytes()
    try:
        c = x509.load_pem_x509_certificate(raw) if b"-----BEGIN" in raw else x509.load_der_x509_certificate(raw)
    except ValueError as exc:
        raise DataError(f"--opcua-cert: {cert}: not an X.509 certificate ({exc})") from None
    raw = key.read_bytes()
    try:
        k = serialization.load_pem_private_key(raw, None) if b"-----BEGIN" in raw else \
            serialization.load_der_private_key(raw, None)
    except (ValueError, TypeError) as exc:
        raise DataError(f"--opcua-key: {key}: not an unencrypted private key ({exc})") from None
    if not isinstance(k, rsa.RSAPrivateKey):
        raise DataError(f"--opcua-key: {key}: Basic256Sha256 needs an RSA key")
    if c.public_key().public_numbers() != k.public_key().public_numbers():
        raise DataError(f"--opcua-key: {key} is not the key of the certificate {cert}")


def check_server_security(ep: Endpoint, sec: Security, option: str = "--opcua") -> None:
    """A server on an address other than the loopback needs a certificate and key (refused otherwise)."""
    if not ep.loopback and not sec.encrypted:
        raise DataError(f"{option} {ep.url}: a server on an address other than 127.0.0.1 needs --opcua-cert and "
                        f"--opcua-key (Basic256Sha256, SignAndEncrypt); refusing to start without them")


async def apply_server_security(server, sec: Security) -> None:
    """Security policies and user check of an asyncua ``Server`` before ``start()``: None (no encryption) only
    without a certificate; with one, Basic256Sha256 SignAndEncrypt only."""
    from asyncua import ua

    if sec.encrypted:
        await server.load_certificate(str(sec.cert))
        await server.load_private_key(str(sec.key))
        server.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt])
    else:
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
    if sec.trusted is not None:
        server.set_certificate_validator(_trust_check(sec.trusted, "client"))
    if sec.user is not None:
        from asyncua.crypto.permission_rules import User, UserRole

        class OneUser:
            def get_user(self, iserver, username=None, password=None, certificate=None):
                if username == sec.user and password == sec.password:
                    return User(role=UserRole.User, name=username)
                return None

        server.iserver.set_user_manager(OneUser())
        server.set_identity_tokens([ua.UserNameIdentityToken])


async def apply_client_security(client, sec: Security) -> None:
    """Security of an asyncua ``Client`` before ``connect()``."""
    if sec.encrypted:
        from asyncua import ua
        from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

        await client.set_security(SecurityPolicyBasic256Sha256, str(sec.cert), str(sec.key),
                                  mode=ua.MessageSecurityMode.SignAndEncrypt)
        if sec.trusted is not None:
            client.certificate_validator = _trust_check(sec.trusted, "server")
    if sec.user is not None:
        client.set_user(sec.user)
        client.set_password(sec.password)
