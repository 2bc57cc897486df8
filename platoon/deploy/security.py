"""Secrets of one run: a password per role, the router's access-control rules, TLS certificates.

``platoon secrets CONFIG --out DIR`` (and ``platoon up``, which writes them
into the run directory) calls :func:`write_secrets`. It writes

* ``<role>.json5`` for every client role (``plant``, ``logger``,
  ``vehicle-<i>``, ``operator`` for ``platoon fault``, ``replay`` for
  ``platoon replay --zenoh``): a fragment of a Zenoh config with the role's
  user name and password and, with TLS, its certificate and key and the run's
  CA. It is what a process lays over its Zenoh config (``--credentials``), and
  Zenoh's own tools take it as their config file (``-c``). A vehicle's also has
  a ``platoon`` section, which its process takes out before Zenoh sees the rest:
  the key it signs its news with, and every vehicle's key to check relayed news
  by (:mod:`platoon.deploy.news`);
* ``router.json5``: the router's user dictionary (``users.txt`` beside it) and
  access-control rules and, with TLS, its certificate (mutual TLS: every client
  must show one from the run's CA);
* ``ca.pem`` (with TLS, or routers on several hosts, which link over mutual
  TLS whatever the mode: the CA's certificate; its key is not kept, rotating
  means writing the whole directory anew) and ``secrets.json``, which says
  for which run, vehicles and mode the directory was written.

The rules are derived from :class:`platoon.deploy.wire.Keys` and deny by default:
a role may publish, receive, declare liveliness, query and answer only what
its process does (see :func:`grants`). A subject is a user name and, with TLS,
also the certificate's common name: a stolen password alone does not pass.
Every file but ``secrets.json`` and ``ca.pem`` is readable by its owner only.
"""

from __future__ import annotations

import base64
import datetime
import ipaddress
import json
import os
import secrets
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from types import MappingProxyType

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from platoon.core.config import SECURITY_MODES, Config
from platoon.core.errors import PlatoonError
from platoon.deploy.layout import sensor_roles
from platoon.deploy.news import new_news_keys
from platoon.deploy.wire import Keys

__all__ = [
    "CERTIFICATE_DAYS",
    "MANIFEST",
    "USERS",
    "Grant",
    "SecretsError",
    "access_control",
    "client_roles",
    "credentials_path",
    "grants",
    "read_manifest",
    "write_secrets",
]

#: The file that says what a secrets directory was written for (no secret in it).
MANIFEST = "secrets.json"
#: The router's user dictionary (``user:password`` lines), named by ``router.json5``.
USERS = "users.txt"
#: How long the certificates are valid: rotate before (``platoon secrets`` again).
CERTIFICATE_DAYS = 90
#: Names the router's certificate is valid for, besides the config's own router host:
#: loopback, and the compose service name the containers dial.
ROUTER_NAMES = ("localhost", "127.0.0.1", "::1", "router")


class SecretsError(PlatoonError, ValueError):
    """A secrets directory that is missing, incomplete, or written for another run."""


@dataclass(frozen=True)
class Grant:
    """What one role may do, as key expressions of its run.

    ``publish``: put. ``listeners``: be told of subscriptions (which a
    publisher needs). ``receive``: subscribe and be sent puts. ``token``:
    declare a liveliness token. ``watch``: follow liveliness tokens.
    ``ask``: query (and be sent the replies). ``answer``: declare a
    queryable (be sent queries, reply).
    """

    publish: tuple[str, ...] = ()
    listeners: tuple[str, ...] = ()
    receive: tuple[str, ...] = ()
    token: tuple[str, ...] = ()
    watch: tuple[str, ...] = ()
    ask: tuple[str, ...] = ()
    answer: tuple[str, ...] = ()


def client_roles(config: Config) -> list[str]:
    """Every role but the routers', in the order their files are written."""
    vehicles = (f"vehicle-{v}" for v in config.network.vehicles)
    return ["plant", "logger", *vehicles, *sensor_roles(config), "operator", "replay"]


def grants(
    keys: Keys,
    vehicles: Sequence[int],
    sensors: Mapping[str, Sequence[int]] = MappingProxyType({}),
    routers: bool = False,
) -> dict[str, Grant]:
    """Role -> :class:`Grant`: exactly the keys each process of run ``keys`` uses.

    Vehicle ``i`` publishes its out-links, estimate, switches, announcements, alarms and
    counters and reads its own measurement, its in-links, the others'
    announcements and alarms, the stop and the operator's faults; the plant publishes
    ``plant/**``, the stop and the scenario's faults and reads the estimates and the faults (an
    operator's sensor fault is the plant's to play); the logger reads
    everything and publishes only its counters; the operator sends faults and
    follows the plant's step; the replay puts whatever was recorded, as data
    only (no liveliness token). A vehicle also declares its readiness token.
    Everyone may follow the run's liveliness and readiness and ask the logger
    whether its messages are in; only the logger answers.

    Over several hosts, ``sensors`` maps each host's sensors role to its
    vehicles, whose measurements it alone publishes (it follows the plant's
    truth and stop); with ``routers`` the routers of the hosts, one user for
    all, may carry everything of the run between each other.
    """
    alive, recorded = keys.all_alive, keys.recorded
    common = {"watch": (alive, keys.all_ready), "ask": (recorded,), "listeners": (keys.everything,)}
    roles = {
        "plant": Grant(
            publish=(f"{keys.root}/plant/**", keys.stop, keys.fault, keys.stats("plant")),
            receive=(keys.all_estimates, keys.fault),  # the operator's sensor faults
            token=(keys.alive("plant"),),
            **common,
        ),
        "logger": Grant(
            publish=(keys.stats("logger"),),
            listeners=(keys.everything,),
            receive=(keys.everything,),
            token=(keys.alive("logger"),),
            watch=(alive,),
            answer=(recorded,),
        ),
        "operator": Grant(publish=(keys.fault,), receive=(keys.truth,), **common),
        "replay": Grant(publish=(keys.everything,), **common),
    }
    for v in vehicles:
        role = f"vehicle-{v}"
        roles[role] = Grant(
            publish=(keys.links_from(v), *keys.reports(v), keys.stats(role)),
            receive=(
                keys.meas(v),
                keys.links_to(v),
                keys.stop,
                keys.all_announcements,
                keys.all_alarms,
                keys.fault,
            ),
            token=(keys.alive(role), keys.ready(role)),
            **common,
        )
    for role, measured in sensors.items():
        roles[role] = Grant(
            publish=(*(keys.meas(v) for v in measured), keys.stats(role)),
            receive=(keys.truth, keys.stop),
            token=(keys.alive(role),),
            **common,
        )
    if routers:
        roles["router"] = Grant(**{field.name: (keys.everything,) for field in fields(Grant)})
    return roles


#: Grant field -> the Zenoh messages it allows, as (messages, flow) pairs: ``ingress`` is what
#: the router takes from the role's session, ``egress`` what it sends it. A publisher must be
#: told of the subscribers (and an asker of the queryables): a declared publisher sends
#: nothing while it knows of none. Zenoh checks that a declaration's key expression lies
#: within a rule's, and a subscription's (``link/*/2``) is wider than a publisher's key
#: (``link/1/*``), so a publisher is told of every subscription of the run: it learns
#: where others listen, not what they hear.
_ZENOH_MESSAGES: dict[str, tuple[tuple[tuple[str, ...], str], ...]] = {
    "publish": ((("put", "delete"), "ingress"),),
    "listeners": ((("declare_subscriber",), "egress"),),
    "receive": ((("declare_subscriber",), "ingress"), (("put", "delete"), "egress")),
    "token": ((("liveliness_token",), "ingress"),),
    "watch": (
        (("declare_liveliness_subscriber", "liveliness_query"), "ingress"),
        (("liveliness_token", "reply"), "egress"),
    ),
    "ask": ((("query",), "ingress"), (("reply", "declare_queryable"), "egress")),
    "answer": ((("declare_queryable", "reply"), "ingress"), (("query",), "egress")),
}


def access_control(role_grants: dict[str, Grant], tls: bool) -> dict:
    """The router's ``access_control`` section: deny by default, allow each role its grant.

    A role's subject is its user name (usrpwd) and, with ``tls``, also its
    certificate's common name: both must match. The routers of a run over
    several hosts (role ``router``) are known by their certificate.
    """
    rules, subjects, policies = [], [], []
    for role, grant in role_grants.items():
        ids = []
        for field_name, allowed in _ZENOH_MESSAGES.items():
            key_exprs = list(getattr(grant, field_name))
            for index, (messages, flow) in enumerate(allowed if key_exprs else ()):
                ids.append(f"{role}/{field_name}/{index}")
                rules.append(
                    {
                        "id": ids[-1],
                        "messages": list(messages),
                        "flows": [flow],
                        "permission": "allow",
                        "key_exprs": key_exprs,
                    }
                )
        if role == "router":
            # The other hosts' routers, over the mesh's mutual TLS. Zenoh's password check only
            # lets the dialed router check the dialer, so a router that dials knows the one it
            # reached by its certificate alone (and the dialed one checks the password too).
            subject = {"id": role, "cert_common_names": [role]}
        else:
            subject = {"id": role, "usernames": [role]}
            if tls:
                subject["cert_common_names"] = [role]
        subjects.append(subject)
        policies.append({"id": role, "rules": ids, "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def credentials_path(directory: Path | str, role: str) -> Path:
    """The file of ``role``'s credentials in a secrets directory."""
    return Path(directory) / f"{role}.json5"


def write_secrets(directory: Path, config: Config, run: str, tls: bool) -> Path:
    """Write run ``run``'s secrets into ``directory`` (created, mode 0700); returns it.

    Writing into a directory that holds secrets replaces them all: that is how
    they are rotated. The router's certificate is valid for loopback, the
    compose service name, the host of the config's ``[zenoh] router`` and the
    address of every host of ``[hosts]``; over several hosts the routers share
    one user, certificate and key, which they show each other too (mutual TLS).
    """
    keys = Keys(run)
    roles = client_roles(config)
    directory.mkdir(parents=True, exist_ok=True)
    directory.chmod(0o700)
    passwords = {role: secrets.token_urlsafe(24) for role in ["router", *roles]}
    _write_private(directory / USERS, "".join(f"{role}:{pw}\n" for role, pw in passwords.items()))
    mesh = len(config.hosts) > 1  # routers that link to each other, over mutual TLS
    authority = _Authority.create() if tls or mesh else None
    router = {
        "transport": {
            "auth": {"usrpwd": {"user": "router", "password": passwords["router"], "dictionary_file": USERS}}
        },
        "access_control": access_control(
            grants(keys, config.network.vehicles, sensor_roles(config), routers=mesh), tls
        ),
    }
    if authority is not None:
        hosts = [_endpoint_host(config.zenoh.router), *(host.address for host in config.hosts)]
        names = list(ROUTER_NAMES)
        names += [h for h in dict.fromkeys(hosts) if h and h not in (*ROUTER_NAMES, "0.0.0.0", "::")]
        key, certificate = authority.issue("router", names)
        router["transport"]["link"] = {
            "tls": {
                "root_ca_certificate_base64": authority.certificate_base64,
                "listen_private_key_base64": key,
                "listen_certificate_base64": certificate,
                "connect_private_key_base64": key,  # what it shows the routers it dials
                "connect_certificate_base64": certificate,
                "enable_mtls": True,
            }
        }
        (directory / "ca.pem").write_bytes(authority.certificate_pem)
    else:
        (directory / "ca.pem").unlink(missing_ok=True)
    _write_private(credentials_path(directory, "router"), json.dumps(router, indent=2) + "\n")
    news = new_news_keys(list(config.network.vehicles))
    public = {str(vehicle): pair[1] for vehicle, pair in news.items()}
    for role in roles:
        transport: dict = {"auth": {"usrpwd": {"user": role, "password": passwords[role]}}}
        if tls:
            key, certificate = authority.issue(role, (role,))
            transport["link"] = {
                "tls": {
                    "root_ca_certificate_base64": authority.certificate_base64,
                    "connect_private_key_base64": key,
                    "connect_certificate_base64": certificate,
                    "enable_mtls": True,
                }
            }
        credentials: dict = {"transport": transport}
        if role.startswith("vehicle-"):  # its own news key, and everyone's to check relayed news by
            own = news[int(role.removeprefix("vehicle-"))][0]
            credentials["platoon"] = {"news_key": own, "news_keys": public}
        _write_private(credentials_path(directory, role), json.dumps(credentials, indent=2) + "\n")
    manifest = {
        "run": run,
        "vehicles": list(config.network.vehicles),
        "mode": "tls" if tls else "auth",
        "written": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "roles": ["router", *roles],
    }
    (directory / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return directory


def read_manifest(directory: Path, config: Config, run: str, mode: str) -> dict:
    """Check that ``directory`` holds secrets for ``run`` of ``config`` in ``mode``; its manifest.

    Raises
    ------
    SecretsError
        No manifest, or one written for another run, other vehicles or mode.
    """
    if mode not in SECURITY_MODES or mode == "open":
        raise SecretsError(f"security mode {mode!r} takes no secrets")
    try:
        manifest = json.loads((directory / MANIFEST).read_text())
    except (OSError, json.JSONDecodeError):
        raise SecretsError(f"{directory}: no secrets here (write them with `platoon secrets`)") from None
    wanted = {"run": run, "vehicles": list(config.network.vehicles), "mode": mode}
    for field_name, value in wanted.items():
        if manifest.get(field_name) != value:
            raise SecretsError(
                f"{directory}: secrets for {field_name} {manifest.get(field_name)!r}, "
                f"this run needs {value!r}"
            )
    missing = [r for r in manifest["roles"] if not credentials_path(directory, r).is_file()]
    if missing:
        raise SecretsError(f"{directory}: no credentials for {', '.join(missing)}")
    return manifest


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path``, readable and writable by its owner only (also when it existed)."""
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(descriptor, 0o600)
    with os.fdopen(descriptor, "w") as file:
        file.write(text)


class _Authority:
    """A run's certificate authority (ECDSA P-256): issues one certificate per role, CN = role."""

    def __init__(self, key: ec.EllipticCurvePrivateKey, certificate: x509.Certificate) -> None:
        self.key, self.certificate = key, certificate

    @classmethod
    def create(cls) -> _Authority:
        key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "platoon run CA")])
        usage = x509.KeyUsage(
            digital_signature=True,
            key_cert_sign=True,
            crl_sign=True,
            content_commitment=False,
            key_encipherment=False,
            data_encipherment=False,
            key_agreement=False,
            encipher_only=False,
            decipher_only=False,
        )
        certificate = (
            _valid_from_now(x509.CertificateBuilder())
            .subject_name(name)
            .issuer_name(name)
            .public_key(key.public_key())
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(usage, critical=True)
            .sign(key, hashes.SHA256())
        )
        return cls(key, certificate)

    @property
    def certificate_pem(self) -> bytes:
        return self.certificate.public_bytes(serialization.Encoding.PEM)

    @property
    def certificate_base64(self) -> str:
        return base64.b64encode(self.certificate_pem).decode()

    def issue(self, role: str, names: Sequence[str]) -> tuple[str, str]:
        """A new key and certificate for ``role`` valid for ``names``, both PEM in base64."""
        key = ec.generate_private_key(ec.SECP256R1())
        certificate = (
            _valid_from_now(x509.CertificateBuilder())
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, role)]))
            .issuer_name(self.certificate.subject)
            .public_key(key.public_key())
            .add_extension(x509.SubjectAlternativeName([_general_name(n) for n in names]), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .sign(self.key, hashes.SHA256())
        )
        key_pem = key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
        certificate_pem = certificate.public_bytes(serialization.Encoding.PEM)
        return base64.b64encode(key_pem).decode(), base64.b64encode(certificate_pem).decode()


def _valid_from_now(builder: x509.CertificateBuilder) -> x509.CertificateBuilder:
    now = datetime.datetime.now(datetime.UTC)
    return (
        builder.serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))  # a neighbour's clock may be a little behind
        .not_valid_after(now + datetime.timedelta(days=CERTIFICATE_DAYS))
    )


def _endpoint_host(endpoint: str) -> str | None:
    """The host of ``tcp/HOST:PORT`` (``[::1]`` unbracketed); None for an endpoint without one."""
    address = endpoint.split("/", 1)[-1].split("#", 1)[0].split("?", 1)[0]
    host, separator, _ = address.rpartition(":")
    return host.strip("[]") or None if separator else None


def _general_name(name: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(name))
    except ValueError:
        return x509.DNSName(name)
