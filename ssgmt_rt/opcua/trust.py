"""The OPC UA server's trust list of client application certificates, kept as OPC UA servers keep
it (OPC 10000-12's certificate store layout): ``trusted/`` the certificates of the client
applications allowed to open a session, ``rejected/`` those refused (copied there so that an
administrator can look at one and trust it: ``ssgmt opcua --trust FILE``), ``crl/`` revocation
lists. A client's certificate is checked when it creates a session (asyncua's
``CertificateValidator`` with its ``TRUSTED_VALIDATION`` set: validity period, application URI,
key usage, client role, trusted directly or by a trusted CA, not revoked); the directories are
read again whenever they change, so trusting a client needs no restart.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
from pathlib import Path
from typing import Any

log = logging.getLogger("ssgmt_rt.opcua")
MAX_REJECTED = 100  # certificates kept in rejected/ (the oldest go first)
CERT_MAX_BYTES = 1 << 16


def thumbprint(der: bytes) -> str:
    """The certificate's SHA-1 thumbprint (what OPC UA tools show), hex."""
    return hashlib.sha1(der).hexdigest()


def _der(raw: bytes, what: str) -> bytes:
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding

    from ssgmt_rt.config import UserError

    try:
        if raw.lstrip().startswith(b"-----BEGIN"):
            return x509.load_pem_x509_certificate(raw).public_bytes(Encoding.DER)
        x509.load_der_x509_certificate(raw)
        return raw
    except ValueError as exc:
        raise UserError(f"{what}: not an X.509 certificate (DER or PEM): {exc}") from None


def _file_name(der: bytes) -> str:
    from cryptography import x509

    cert = x509.load_der_x509_certificate(der)
    cn = cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(cn[0].value) if cn else "client")[:40] or "client"
    return f"{name}-{thumbprint(der)[:16]}.der"


class TrustList:
    """The validator handed to ``Server.set_certificate_validator``, over a PKI directory."""

    def __init__(self, root: Path, trusted: Path | None = None):
        from asyncua.crypto.truststore import TrustStore
        from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions

        self.root = Path(root)
        self.trusted = Path(trusted) if trusted is not None else self.root / "trusted"
        self.rejected = self.root / "rejected"
        self.crl = self.root / "crl"
        for d in (self.trusted, self.rejected, self.crl):
            d.mkdir(parents=True, exist_ok=True, mode=0o700)
        self.store = TrustStore([self.trusted], [self.crl])
        opts = CertificateValidatorOptions
        self.validator = CertificateValidator(opts.TRUSTED_VALIDATION | opts.PEER_CLIENT, self.store)
        self._stamp: tuple | None = None
        self.accepted = 0
        self.refused = 0

    def _now(self) -> tuple:
        out = []
        for d in (self.trusted, self.crl):
            try:
                out += sorted((e.name, e.stat().st_mtime_ns, e.stat().st_size) for e in os.scandir(d))
            except OSError:
                pass
        return tuple(out)

    async def __call__(self, cert: Any, app_description: Any) -> None:
        from asyncua.common.utils import ServiceError
        from cryptography.hazmat.primitives.serialization import Encoding

        stamp = self._now()
        if stamp != self._stamp:  # trusted/ or crl/ changed: read them again
            await self.store.load()
            self._stamp = stamp
        der = cert.public_bytes(Encoding.DER)
        uri = getattr(app_description, "ApplicationUri", "?")
        try:
            await self.validator.validate(cert, app_description)
        except ServiceError as exc:
            self.refused += 1
            saved = self._keep_rejected(der)
            log.warning(
                "refused the client %s (certificate %s): %s; saved as %s (trust it: ssgmt opcua --trust %s)",
                uri,
                thumbprint(der),
                _code_name(exc.code),
                saved,
                saved,
            )
            raise
        self.accepted += 1
        log.info("client %s (certificate %s) trusted", uri, thumbprint(der))

    def _keep_rejected(self, der: bytes) -> Path | None:
        try:
            path = self.rejected / _file_name(der)
            if not path.exists():
                path.write_bytes(der)
            old = sorted(self.rejected.glob("*.der"), key=lambda p: p.stat().st_mtime)
            for p in old[:-MAX_REJECTED]:
                p.unlink(missing_ok=True)
            return path
        except (OSError, ValueError):
            return None


def _code_name(code: int) -> str:
    from asyncua import ua

    for name, value in vars(ua.StatusCodes).items():
        if value == code and name.startswith("Bad"):
            return name
    return f"0x{code:08x}"


def trust(trusted_dir: Path, path: Path) -> Path:
    """Copy a client's certificate (DER or PEM) into the trusted directory, as DER; its path."""
    from ssgmt_rt.config import read_file_bytes

    der = _der(read_file_bytes(path, "--trust", CERT_MAX_BYTES), f"--trust {path}")
    trusted_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
    out = trusted_dir / _file_name(der)
    out.write_bytes(der)
    return out
