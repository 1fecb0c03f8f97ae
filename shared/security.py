"""Who may connect to the bus and what each may do: Zenoh's own mutual TLS and access control.

Every process authenticates with the certificate of its role (`exo certs init DIR` makes them: a
local CA, one certificate + key per role, the common name = the role). Remote sessions use TLS
(mutual), local ones on loopback the role's password; the router renders `RULES` into Zenoh's
`access_control` block, default deny: a message no rule allows
is dropped by the router. docs/security.md has the table, the threat model and what it leaves open.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shared import keys
from shared.config import ConfigError
from shared.processes import PROCESSES

# The operator's tools (`exo pilot`, `exo status`, `exo replay`, `exo calibrate`: the pilot interface)
# and the supervisor of `exo up` are roles without a row in the process table.
TOOL_ROLES = ("pilot", "supervisor")
# One certificate per role: every process of the table and the tools. `router` is the server side of
# every TLS link; the rest are clients.
ROLES = (*(p.name for p in PROCESSES), *TOOL_ROLES)
CA_CERT, CA_KEY = "ca.pem", "ca.key"
USERS_FILE = "users.txt"  # the router's dictionary of every role's password (0600)
LOOPBACK_INTERFACE = "lo"

# Process (liveliness) names that authenticate as another role: the operator's tools are the pilot
# interface (`exo pilot`, `exo status`, `exo replay`).
NODE_ROLES = {"pilot-show": "pilot", "status": "pilot", "replay": "pilot", "calibrate": "pilot"}


class SecurityError(ConfigError):
    """A credential that cannot be used; the message names the file and the role."""


def role_of(node_name: str, override: str = "") -> str:
    role = override or NODE_ROLES.get(node_name, node_name)
    if role not in ROLES:
        raise SecurityError(f"security: process {node_name!r} has no role; one of {', '.join(ROLES)}"
                            " (set security.role)")
    return role


def cert_path(directory: Path, role: str) -> Path:
    return directory / f"{role}.pem"


def key_path(directory: Path, role: str) -> Path:
    return directory / f"{role}.key"


def password_path(directory: Path, role: str) -> Path:
    return directory / f"{role}.password"


# -- the rules ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Rule:
    role: str
    puts: tuple[str, ...]  # key expressions this role may put (and delete, and answer queries on)
    names: tuple[str, ...] = ()  # process names of the role besides the role itself (health, liveliness)
    # Keys the role subscribes to one by one but may not put: Zenoh's log of a refusal on these may be
    # the subscription's (exo/acl_log.py); every role may subscribe to everything (READABLE).
    subscribes: tuple[str, ...] = ()


PILOT_KEYS = (keys.ALL_PILOT,)
# Besides these, every role puts its own exo/health/<name>, exo/fault and its liveliness token. The
# processes' rows come from the table (shared/processes.py: `puts`, `subscribes`); the router's own
# session is inside the router, no rule applies to it.
RULES: tuple[Rule, ...] = (
    *(Rule(p.name, p.puts, subscribes=p.subscribes) for p in PROCESSES if p.name != "router"),
    Rule("pilot", (*PILOT_KEYS, f"{keys.REPLAY_PREFIX}/**"), names=tuple(NODE_ROLES)),
    Rule("supervisor", ()),
)
# What every authenticated role may read: subscribe, receive, query the router's memory, watch liveliness.
READABLE = (keys.EVERYTHING, f"{keys.REPLAY_PREFIX}/**")
_ADV = "/@adv/**"  # zenoh-ext advanced publishers: liveliness + history queryable under the key


def _own(rule: Rule) -> tuple[str, ...]:
    names = (rule.role, *rule.names)
    return (*(keys.health(n) for n in names), keys.FAULT)


def _alive(rule: Rule) -> list[str]:
    return [keys.alive(n) for n in (rule.role, *rule.names)]


def access_control(live_commands: bool = False) -> dict[str, Any]:
    """`RULES` as Zenoh's `access_control` config block (default deny)."""
    rules: list[dict[str, Any]] = [
        {"id": "read", "permission": "allow", "flows": ["ingress", "egress"], "key_exprs": list(READABLE),
         "messages": ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"], "key_exprs": list(READABLE),
         "messages": ["put", "delete", "reply", "liveliness_token", "declare_queryable"]},
    ]
    every = [r.role for r in RULES]
    subjects = [{"id": "any-role", "cert_common_names": every}, {"id": "any-role-local", **_local(every)}]
    policies = [{"id": "any-role", "rules": ["read", "deliver"], "subjects": ["any-role", "any-role-local"]}]
    for rule in RULES:
        puts = list(_own(rule)) + list(rule.puts) + (list(PILOT_KEYS) if rule.role == "live" and live_commands
                                                      else [])
        rules += [
            {"id": f"{rule.role}-put", "permission": "allow", "flows": ["ingress"], "key_exprs": puts,
             "messages": ["put", "delete", "reply"]},
            {"id": f"{rule.role}-announce", "permission": "allow", "flows": ["ingress"],
             "key_exprs": _alive(rule) + [k + _ADV for k in puts], "messages": ["liveliness_token"]},
            {"id": f"{rule.role}-history", "permission": "allow", "flows": ["ingress"],
             "key_exprs": [k + _ADV for k in puts], "messages": ["declare_queryable"]},
        ]
        subjects += [{"id": rule.role, "cert_common_names": [rule.role]},
                     {"id": f"{rule.role}-local", **_local([rule.role])}]
        policies.append({"id": rule.role, "rules": [f"{rule.role}-{p}" for p in ("put", "announce", "history")],
                         "subjects": [rule.role, f"{rule.role}-local"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def may_put(role: str, key: str, live_commands: bool = False) -> bool:
    """Whether the rules let `role` put the concrete `key` (for docs and checks; the router decides)."""
    import zenoh

    for rule in RULES:
        if rule.role == role:
            puts = _own(rule) + rule.puts + (PILOT_KEYS if role == "live" and live_commands else ())
            return any(zenoh.KeyExpr(p).includes(zenoh.KeyExpr(key)) for p in puts)
    return False


def is_attempt(role: str, key: str) -> bool:
    """Whether Zenoh's refusal of `role` putting `key` can only come from a put: `key` is a key of the
    contract (some role may put it; not a prefix, a wildcard or a liveliness key) that `role` does
    not subscribe to one by one."""
    import zenoh

    if "*" in key or "$" in key or not any(may_put(r.role, key, live_commands=True) for r in RULES):
        return False
    subscribes = next((r.subscribes for r in RULES if r.role == role), ())
    return not any(zenoh.KeyExpr(s).includes(zenoh.KeyExpr(key)) for s in subscribes)


# -- endpoints and TLS -------------------------------------------------------------------------
def _local(roles: list[str]) -> dict[str, Any]:
    """A session on the loopback interface authenticated by a role's password (never one from outside)."""
    return {"usernames": roles, "interfaces": [LOOPBACK_INTERFACE]}


def endpoint_address(endpoint: str) -> tuple[str, str, str]:
    """`tcp/[::1]:7447#iface=lo` → ("tcp", "::1", "7447")."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.split("#")[0].rpartition(":")
    return proto, host.strip("[]"), port


def is_loopback(endpoint: str) -> bool:
    return endpoint_address(endpoint)[1] in ("127.0.0.1", "::1", "localhost")


def secure_endpoints(endpoints: list[str]) -> list[str]:
    """With security on, a `tcp/` endpoint off loopback is served as `tls/` on the same address and
    port; on loopback it stays TCP, with the role's password (docs/security.md: why)."""
    return ["tls/" + e[4:] if e.startswith("tcp/") and not is_loopback(e) else e for e in endpoints]


def usrpwd_config(directory: Path, role: str, router: bool) -> dict[str, Any]:
    """Zenoh's `transport/auth/usrpwd`: the router's dictionary of every role, or this role's own."""
    if router:
        return {"dictionary_file": str(directory / USERS_FILE)}
    return {"user": role, "password": password_path(directory, role).read_text().strip()}


def tls_config(directory: Path, role: str, listen: bool) -> dict[str, Any]:
    """Zenoh's `transport/link/tls` block: mutual TLS against the local CA, this role's certificate."""
    side = "listen" if listen else "connect"
    return {"root_ca_certificate": str(directory / CA_CERT), "enable_mtls": True,
            f"{side}_certificate": str(cert_path(directory, role)),
            f"{side}_private_key": str(key_path(directory, role)),
            "close_link_on_expiration": True}


def check_credentials(directory: Path, role: str, now: datetime.datetime | None = None) -> datetime.datetime:
    """The role's certificate expiry; SecurityError naming the file and the role when it is missing,
    unreadable, not this role's, not signed by the CA, expired or not yet valid, or its key is open."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    now = now or datetime.datetime.now(datetime.UTC)
    ca = _load_cert(directory / CA_CERT, "the CA")
    cert = _load_cert(cert_path(directory, role), role)
    path = cert_path(directory, role)
    names = cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)
    cn = str(names[0].value) if names else ""
    if cn != role:
        raise SecurityError(f"security: certificate for role {role!r} names role {cn!r} ({path})")
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, Exception) as exc:  # InvalidSignature has no common base
        raise SecurityError(f"security: certificate of role {role!r} not signed by {directory / CA_CERT}:"
                            f" {exc or type(exc).__name__} ({path})") from exc
    if now > cert.not_valid_after_utc:
        raise SecurityError(f"security: certificate of role {role!r} expired {cert.not_valid_after_utc:%Y-%m-%d}"
                            f" ({path})")
    if now < cert.not_valid_before_utc:
        raise SecurityError(f"security: certificate of role {role!r} not valid before"
                            f" {cert.not_valid_before_utc:%Y-%m-%d} ({path})")
    key = key_path(directory, role)
    data = _secret(key, "key", role)
    _secret(directory / USERS_FILE if role == "router" else password_path(directory, role), "password", role)
    try:
        private = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise SecurityError(f"security: key of role {role!r} is not a PEM private key ({key})") from exc
    der, spki = serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    if private.public_key().public_bytes(der, spki) != cert.public_key().public_bytes(der, spki):
        raise SecurityError(f"security: key of role {role!r} does not match its certificate ({key})")
    return cert.not_valid_after_utc


def _secret(path: Path, what: str, role: str) -> bytes:
    """A file only its owner may read."""
    try:
        mode = path.stat().st_mode
        data = path.read_bytes()
    except FileNotFoundError as exc:
        raise SecurityError(f"security: {what} of role {role!r}: no such file ({path})") from exc
    except OSError as exc:
        raise SecurityError(f"security: {what} of role {role!r}: cannot read: {exc.strerror} ({path})") from exc
    if mode & 0o077:
        raise SecurityError(f"security: {what} of role {role!r} is readable by others (mode {mode & 0o777:o},"
                            f" expected 600) ({path})")
    return data


def _load_cert(path: Path, role: str) -> Any:
    from cryptography import x509

    try:
        data = path.read_bytes()
    except FileNotFoundError as exc:
        raise SecurityError(f"security: certificate of {_who(role)}: no such file (run `exo certs init"
                            f" {path.parent}`) ({path})") from exc
    except OSError as exc:
        raise SecurityError(f"security: certificate of {_who(role)}: cannot read: {exc.strerror} ({path})") from exc
    try:
        return x509.load_pem_x509_certificate(data)
    except ValueError as exc:
        raise SecurityError(f"security: certificate of {_who(role)} is not a PEM certificate ({path})") from exc


def _who(role: str) -> str:
    return role if role == "the CA" else f"role {role!r}"


def security_dir(path: str) -> Path:
    from shared.config import PROJECT_ROOT

    p = Path(os.path.expanduser(path))
    return p if p.is_absolute() else PROJECT_ROOT / p
