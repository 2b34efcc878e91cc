"""Ed25519 signatures of finished MCAP logs (``twin keygen``, ``--sign-key``, ``twin verify --key``).

Every integrity mark inside a log (CRCs, the ``artifacts`` hashes, ``run_end.report_sha256``, the manifest) is a
hash anyone can recompute after rewriting the file. A signature needs the private key, so it holds against the
people who produce or handle the log, as long as they do not hold that key.

- ``keygen(folder)`` writes ``twin-signing.key`` (PKCS#8 PEM, mode 0600) and ``twin-signing.pub``
  (SubjectPublicKeyInfo PEM); an existing key file is never overwritten.
- ``sign_log(log, key)`` signs the finished log: the digest is the SHA-256 of every byte of the file, i.e. the
  magic and every record in order (header, schemas, channels, chunks with their messages, attachments,
  metadata, summary, footer). The signed message is ``SIGNED_PREFIX`` + that digest (hex) + the file size; the
  signature goes into a sidecar ``<stem>.sig.json`` next to the log (written atomically), so the log's bytes —
  and its manifest's hash of them — stay those of the run.
- ``check_signature(log, public_key)`` refuses an unsigned log (no sidecar), a signature by another key, and
  any change of the log after signing (one byte, or a complete rewrite with every hash updated).
A private key file that its group or others may read is refused. The cryptography is the ``cryptography``
package's Ed25519 (RFC 8032); nothing here is home-made. Knows MCAP files and keys, nothing of the table.
"""
from __future__ import annotations

import base64
import contextlib
import hashlib
import json
import stat
from pathlib import Path
from ..errors import InputError

PRIVATE_NAME = "twin-signing.key"
PUBLIC_NAME = "twin-signing.pub"
FORMAT = "hltst-twin-log-signature/1"
SIGNED_PREFIX = b"hltst-twin log signature v1\n"
#: a key file larger than this is not a key [bytes]; a sidecar larger than this is not a signature
MAX_KEY_BYTES = 16 * 1024


class SigningError(InputError, ValueError):
    """A key or signature problem the user can fix; str() says which file and why."""


def signature_path(log_path: Path) -> Path:
    log_path = Path(log_path)
    return log_path.with_name(log_path.stem + ".sig.json")


def _file_digest(path: Path) -> tuple[str, int]:
    h = hashlib.sha256()
    n = 0
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
            n += len(block)
    return h.hexdigest(), n


def _message(digest: str, size: int) -> bytes:
    return SIGNED_PREFIX + f"sha256={digest} bytes={size}\n".encode()


def _fingerprint(public_key) -> str:
    from cryptography.hazmat.primitives import serialization

    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()


def keygen(folder: Path) -> tuple[Path, Path]:
    """A new Ed25519 key pair in ``folder`` (created, mode 0700, when missing; its parent must exist). Returns
    (private key path, public key path); refuses (SigningError) when either file exists."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from .atomic import write_atomic

    folder = Path(folder)
    made = not folder.exists()
    if made:
        if not folder.parent.is_dir():
            raise SigningError(f"{folder}: no folder {folder.parent} to create it in")
        folder.mkdir(mode=0o700)
    if not folder.is_dir():
        raise SigningError(f"{folder}: not a folder")
    priv_path, pub_path = folder / PRIVATE_NAME, folder / PUBLIC_NAME
    for p in (priv_path, pub_path):
        if p.exists() or p.is_symlink():
            raise SigningError(f"{p} exists; twin keygen never overwrites a key")
    key = Ed25519PrivateKey.generate()
    private_pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption())
    public_pem = key.public_key().public_bytes(serialization.Encoding.PEM,
                                               serialization.PublicFormat.SubjectPublicKeyInfo)
    # each key: temporary name with its mode from the creation, fsync, hard link (fails on an existing name), so
    # a reader never sees a partial key and nothing is overwritten; a pair is written whole or not at all
    written = []
    try:
        for path, pem, mode in ((priv_path, private_pem, 0o600), (pub_path, public_pem, 0o644)):
            write_atomic(path, pem, exclusive=True, mode=mode)
            written.append(path)
    except BaseException as exc:
        for path in written:
            path.unlink(missing_ok=True)
        if made:
            with contextlib.suppress(OSError):
                folder.rmdir()   # ours, and empty again
        if isinstance(exc, FileExistsError):
            raise SigningError(f"{exc.filename or priv_path} appeared while writing; twin keygen never overwrites "
                               f"a key") from None
        raise
    return priv_path, pub_path


def _read_key_file(path: Path) -> bytes:
    path = Path(path)
    try:
        st = path.stat()
    except OSError as exc:
        raise SigningError(f"{path}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise SigningError(f"{path}: not a regular file")
    if st.st_size > MAX_KEY_BYTES:
        raise SigningError(f"{path}: {st.st_size} bytes is not a key file (at most {MAX_KEY_BYTES})")
    try:
        return path.read_bytes()
    except OSError as exc:
        raise SigningError(f"{path}: {exc.strerror or exc}") from None


def load_private_key(path: Path):
    """The Ed25519 private key in ``path``; refused when the file is group- or world-readable (or -writable)."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    path = Path(path)
    data = _read_key_file(path)
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise SigningError(f"{path}: mode {mode:04o} lets others read the private key; chmod 600 {path}")
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise SigningError(f"{path}: not an unencrypted PEM private key ({str(exc)[:120]})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise SigningError(f"{path}: a {type(key).__name__}, not an Ed25519 private key (twin keygen writes one)")
    return key


def load_public_key(path: Path):
    """The Ed25519 public key in ``path`` (PEM)."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    data = _read_key_file(Path(path))
    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, TypeError) as exc:
        raise SigningError(f"{path}: not a PEM public key ({str(exc)[:120]})") from None
    if not isinstance(key, Ed25519PublicKey):
        raise SigningError(f"{path}: a {type(key).__name__}, not an Ed25519 public key")
    return key


def sign_log(log_path: Path, key) -> Path:
    """Sign the finished log ``log_path`` with ``key`` (an Ed25519 private key or the path of one); writes
    ``<stem>.sig.json`` atomically and returns its path."""
    from .atomic import write_atomic

    if not hasattr(key, "sign"):
        key = load_private_key(key)
    log_path = Path(log_path)
    digest, size = _file_digest(log_path)
    sig = key.sign(_message(digest, size))
    doc = {"format": FORMAT, "algorithm": "Ed25519", "log": log_path.name, "sha256": digest, "bytes": size,
           "public_key_sha256": _fingerprint(key.public_key()),
           "signature": base64.b64encode(sig).decode()}
    return write_atomic(signature_path(log_path), json.dumps(doc, indent=2) + "\n")


def check_signature(log_path: Path, public_key, digest: tuple[str, int] | None = None) -> tuple[bool, str]:
    """(ok, one sentence): the log's sidecar signature is by ``public_key`` (a key or the path of one) over
    the log's current bytes; ``digest``: their (SHA-256 hex, size) when the caller has just read them (``twin
    verify``'s manifest check), else they are read here."""
    from cryptography.exceptions import InvalidSignature

    if not hasattr(public_key, "verify"):
        public_key = load_public_key(public_key)
    log_path = Path(log_path)
    sig_path = signature_path(log_path)
    if not sig_path.exists():
        return False, f"unsigned: no signature {sig_path.name} next to the log"
    try:
        if sig_path.stat().st_size > MAX_KEY_BYTES:
            raise ValueError(f"{sig_path.stat().st_size} bytes")
        doc = json.loads(sig_path.read_bytes())
        if not isinstance(doc, dict) or doc.get("format") != FORMAT or doc.get("algorithm") != "Ed25519":
            raise ValueError(f"not a {FORMAT} document")
        sig = base64.b64decode(str(doc["signature"]), validate=True)
        signed_digest, signed_size = str(doc["sha256"]), int(doc["bytes"])
        signer = str(doc.get("public_key_sha256", ""))
    except OSError as exc:
        return False, f"cannot read {sig_path.name}: {exc.strerror or exc}"
    except (ValueError, KeyError, TypeError) as exc:
        return False, f"{sig_path.name} is not a signature: {type(exc).__name__}: {str(exc)[:160]}"
    mine = _fingerprint(public_key)
    if signer != mine:
        return False, (f"signed by another key (key SHA-256 {signer[:16]}…), not by this public key "
                       f"({mine[:16]}…)")
    digest, size = digest if digest is not None else _file_digest(log_path)
    try:
        public_key.verify(sig, _message(signed_digest, signed_size))
    except InvalidSignature:
        return False, "the signature does not verify with this public key (the signature file was changed)"
    if (digest, size) != (signed_digest, signed_size):
        return False, (f"the log changed after signing: SHA-256 {digest[:16]}… ({size} bytes), signed "
                       f"{signed_digest[:16]}… ({signed_size} bytes)")
    return True, f"Ed25519 signature by key {mine[:16]}… over the log's {size} bytes (SHA-256 {digest[:16]}…)"
