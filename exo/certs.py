"""`exo certs`: the local CA and one certificate + key per role (shared/security.py), for mutual TLS.

EC P-256 keys and, per role, a random password (`ROLE.password`; the router's dictionary `users.txt`)
for the sessions on loopback, all written 0600 (the CA key too: it mints identities; keep it off the exoskeleton where
you can). The router's certificate names every address clients connect to (`--host`): with name
verification on, a client refuses a router whose certificate does not name the address it dialled.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import secrets
from pathlib import Path

from shared.security import (
    CA_CERT,
    CA_KEY,
    ROLES,
    USERS_FILE,
    SecurityError,
    cert_path,
    check_credentials,
    key_path,
    password_path,
)

DEFAULT_HOSTS = ("localhost", "127.0.0.1", "::1")


def _write(path: Path, data: bytes, mode: int) -> None:
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(tmp, mode)  # whatever the umask
    os.replace(tmp, path)


def _san(hosts: list[str]):
    from cryptography import x509

    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def init(directory: Path, hosts: list[str], days: int = 365, force: bool = False) -> list[Path]:
    """A new CA and a certificate per role in `directory`; refuses to overwrite unless `force`."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    directory.mkdir(parents=True, exist_ok=True, mode=0o700)
    existing = [p for p in (directory / CA_CERT, directory / CA_KEY) if p.exists()]
    if existing and not force:
        raise SecurityError(f"certs: a CA is already there; --force replaces it and every role's certificate"
                            f" ({existing[0]})")
    now = datetime.datetime.now(datetime.UTC) - datetime.timedelta(minutes=5)  # clock skew between hosts
    until = now + datetime.timedelta(days=days)

    def pem_key(key) -> bytes:
        return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "exo-hlc local CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now).not_valid_after(until)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    _write(directory / CA_KEY, pem_key(ca_key), 0o600)
    _write(directory / CA_CERT, ca.public_bytes(serialization.Encoding.PEM), 0o644)
    written = [directory / CA_CERT, directory / CA_KEY]
    for role in ROLES:
        key = ec.generate_private_key(ec.SECP256R1())
        usage = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if role == "router" else [])
        builder = (x509.CertificateBuilder()
                   .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, role)]))
                   .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
                   .not_valid_before(now).not_valid_after(until)
                   .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                   .add_extension(x509.ExtendedKeyUsage(usage), critical=False))
        if role == "router":
            builder = builder.add_extension(_san(hosts), critical=False)
        cert = builder.sign(ca_key, hashes.SHA256())
        _write(key_path(directory, role), pem_key(key), 0o600)
        _write(cert_path(directory, role), cert.public_bytes(serialization.Encoding.PEM), 0o644)
        written += [cert_path(directory, role), key_path(directory, role)]
    passwords = {role: secrets.token_urlsafe(24) for role in ROLES if role != "router"}
    for role, password in passwords.items():
        _write(password_path(directory, role), f"{password}\n".encode(), 0o600)
        written.append(password_path(directory, role))
    _write(directory / USERS_FILE, "".join(f"{r}:{p}\n" for r, p in passwords.items()).encode(), 0o600)
    return [*written, directory / USERS_FILE]


def show(directory: Path) -> list[dict[str, str]]:
    """One row per role: its certificate, expiry and whether it can be used (check_credentials)."""
    rows = []
    now = datetime.datetime.now(datetime.UTC)
    for role in ROLES:
        row = {"role": role, "certificate": str(cert_path(directory, role))}
        try:
            expires = check_credentials(directory, role, now)
        except SecurityError as exc:
            row.update(expires="-", days_left="-", status=str(exc).removeprefix("security: "))
        else:
            row.update(expires=f"{expires:%Y-%m-%d %H:%M}Z", days_left=str((expires - now).days), status="ok")
        rows.append(row)
    return rows


def enable(directory: Path, site: Path, tool_role: str = "pilot") -> bool:
    """Make security the site setting: `[security] enabled = true, dir = DIR` in `site`, the file every
    `exo` command reads (shared/config.py), so the operator's tools connect as the loop does. The
    operator's credentials (`tool_role`) must be usable first. False: `site` already said so.
    UserError where `site` sets `[security]` otherwise: this never rewrites what a person wrote."""
    from exo.boundary import UserError
    from shared.config import ConfigError, dump_toml_value, read_site

    try:
        check_credentials(directory, tool_role)
    except SecurityError as exc:
        raise UserError(f"{str(exc).removeprefix('security: ')}; run `exo certs init {directory}` first") from exc
    text = site.read_text() if site.exists() else ""
    try:
        current = read_site(site).get("security") if text.strip() else None
    except ConfigError as exc:
        raise UserError(str(exc)) from exc
    wanted = {"enabled": True, "dir": str(directory)}
    if current is not None:
        if {k: current.get(k) for k in wanted} == wanted:
            return False
        raise UserError(f"site config already has a [security] section; set enabled = true and dir ="
                        f" {dump_toml_value(str(directory))} there", site)
    site.parent.mkdir(parents=True, exist_ok=True)
    lines = "".join(f"{k} = {dump_toml_value(v)}\n" for k, v in wanted.items())
    site.write_text(f"{text}{'' if not text or text.endswith(chr(10)) else chr(10)}\n"
                    f"[security]  # `exo certs enable` (docs/security.md)\n{lines}")
    return True
