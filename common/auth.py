"""Who may do what on the bus: the roles, their access control, and a run's credentials.

On one host, ``comply up`` / ``comply eval`` / ``comply demo`` make a fresh set of credentials
per run (:class:`RunCredentials`): a password per role, a dictionary for the router, and one
file per role that a service (or a tool that should join, e.g. ``comply models`` with the
supervisor's file) is handed. The router admits only sessions that authenticate against the
dictionary (Zenoh's user/password authentication) and lets each role send only what
:data:`ROLE_WRITES` allows (Zenoh's access control by user name), so a local process without the
run's credentials can neither connect nor publish ``command``, ``mode`` or ``task``, nor load a
model. Across machines the same rules are matched by certificate name (``deploy/zenoh/``).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import stat
import tempfile
from dataclasses import dataclass
from pathlib import Path

from common.errors import TransportError

ROLES = ("sim", "controller", "predictor", "supervisor", "recorder")
"""The identities on the bus. A robot bridge is ``sim``; ``comply models`` uses ``supervisor``
(the only role that may change the served models); ``recorder`` only reads."""

ENV_CREDENTIALS = "COMPLY_ZENOH_CREDENTIALS"
"""Environment variable naming a role's credentials file (``--credentials`` overrides it)."""

ROUTER_USER = "router"

_ALL = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]

ROLE_WRITES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "sim": (
        ("put", "liveliness_token"),
        ("state", "log/state", "log/command", "sim/episode", "alive/sim"),
    ),
    "controller": (
        ("put", "query", "liveliness_token"),
        ("command", "control/telemetry", "control/task", "alive/controller"),
    ),
    "predictor": (
        ("put", "declare_queryable", "reply", "liveliness_token"),
        ("predictor/score", "predictor/models", "alive/predictor"),
    ),
    "supervisor": (
        ("put", "query", "declare_queryable", "reply", "liveliness_token"),
        (
            "control/mode",
            "control/task",
            "supervisor/status",
            "predictor/models",
            "alive/supervisor",
        ),
    ),
    "recorder": (("liveliness_token",), ("alive/recorder",)),
}
"""Role → (messages it may send, key suffixes under ``<prefix>/<robot>/`` it may send them on).
Every role may also subscribe to everything and query liveliness."""


def access_control(prefix: str = "comply", subject_field: str = "usernames") -> dict:
    """Zenoh ``access_control`` of the comply roles, default deny.

    subject_field: what identifies a role: ``usernames`` (the run's credentials on one host) or
    ``cert_common_names`` (the TLS deployment's certificates).
    """
    rules = [
        {
            "id": "deliver",
            "messages": list(_ALL),
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [f"{prefix}/**"],
        },
        {
            "id": "read",
            "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [f"{prefix}/**"],
        },
    ]
    subjects = [{"id": "anyone"}, {"id": "services", subject_field: list(ROLES)}]
    policies = [
        {"rules": ["deliver"], "subjects": ["anyone"]},
        {"rules": ["read"], "subjects": ["services"]},
    ]
    for role, (messages, suffixes) in ROLE_WRITES.items():
        rules.append(
            {
                "id": f"{role}-writes",
                "messages": list(messages),
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [f"{prefix}/*/{s}" for s in suffixes],
            }
        )
        subjects.append({"id": role, subject_field: [role]})
        policies.append({"rules": [f"{role}-writes"], "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


@dataclass(frozen=True)
class Credentials:
    """One role's user name and password."""

    user: str
    password: str

    def usrpwd(self) -> dict:
        """The ``transport/auth/usrpwd`` section of a session that authenticates as this role."""
        return {"user": self.user, "password": self.password}


def _check_private(path: Path, what: str) -> os.stat_result:
    """lstat ``path``: a regular file (not a symbolic link) that only its owner can read."""
    try:
        st = path.lstat()
    except OSError as exc:
        raise TransportError(f"{what} {str(path)!r} cannot be read: {exc.strerror}") from exc
    if stat.S_ISLNK(st.st_mode) or not stat.S_ISREG(st.st_mode):
        raise TransportError(f"{what} {str(path)!r} is not a regular file (a symbolic link?)")
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise TransportError(
            f"{what} {str(path)!r} is readable by others (mode {stat.S_IMODE(st.st_mode):o}); "
            "chmod 600 it"
        )
    return st


MAX_CREDENTIALS_BYTES = 4096


def load_credentials(path: str | os.PathLike) -> Credentials:
    """A role's credentials file (JSON ``{"user": ..., "password": ...}``, mode 600).

    Raises TransportError naming the file and what is wrong with it.
    """
    p = Path(path)
    st = _check_private(p, "credentials file")
    if st.st_size > MAX_CREDENTIALS_BYTES:
        raise TransportError(f"credentials file {str(p)!r} is {st.st_size} bytes: not credentials")
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise TransportError(f"credentials file {str(p)!r} is not JSON: {exc}") from exc
    if not isinstance(data, dict) or set(data) != {"user", "password"}:
        raise TransportError(f"credentials file {str(p)!r} must hold exactly 'user' and 'password'")
    user, password = data["user"], data["password"]
    for key, value in (("user", user), ("password", password)):
        if not isinstance(value, str) or not value or ":" in value or "\n" in value:
            raise TransportError(
                f"credentials file {str(p)!r}: {key!r} must be a non-empty string without ':' "
                "or line breaks"
            )
    return Credentials(user, password)


def credentials_from_env() -> Credentials | None:
    """The credentials of ``$COMPLY_ZENOH_CREDENTIALS``, or None if it is not set."""
    path = os.environ.get(ENV_CREDENTIALS)
    return load_credentials(path) if path else None


class RunCredentials:
    """The credentials of one run, in a private folder (mode 700, files 600).

    ``dictionary.txt`` is the router's list of ``user:password``; ``<role>.json`` is the file a
    service of that role is handed; ``router.json`` the router's own.
    """

    def __init__(self, folder: str | os.PathLike, owned: bool = False) -> None:
        self.folder = Path(folder)
        self.owned = owned  # made by us: removed by :meth:`remove`

    @classmethod
    def create(cls, folder: str | os.PathLike | None = None) -> RunCredentials:
        """Fresh random passwords in ``folder`` (created, must not exist) or in a new temporary
        folder that :meth:`remove` deletes."""
        if folder is None:
            path, owned = Path(tempfile.mkdtemp(prefix="comply-auth-")), True
        else:
            path, owned = Path(folder), False
            try:
                path.mkdir(mode=0o700, parents=False)
            except OSError as exc:
                raise TransportError(
                    f"cannot create the credentials folder {str(path)!r}: {exc.strerror}"
                ) from exc
        os.chmod(path, 0o700)
        lines = []
        for user in (*ROLES, ROUTER_USER):
            creds = Credentials(user, secrets.token_urlsafe(24))
            lines.append(f"{creds.user}:{creds.password}")
            _write_private(path / f"{user}.json", json.dumps(creds.usrpwd()) + "\n")
        _write_private(path / "dictionary.txt", "\n".join(lines) + "\n")
        return cls(path, owned)

    @classmethod
    def open_or_create(cls, folder: str | os.PathLike) -> RunCredentials:
        """The credentials in ``folder`` (``comply router --auth``, ``comply sim --host-router
        --auth``), made there first if it holds none."""
        path = Path(folder)
        return cls(path) if (path / "dictionary.txt").exists() else cls.create(path)

    def role_file(self, role: str) -> Path:
        """The credentials file of ``role`` (one of :data:`ROLES`)."""
        if role not in ROLES:
            raise TransportError(f"unknown role {role!r}; roles: {', '.join(ROLES)}")
        return self.folder / f"{role}.json"

    def role(self, role: str) -> Credentials:
        """The credentials of ``role``."""
        return load_credentials(self.role_file(role))

    def router_usrpwd(self) -> dict:
        """The router's ``transport/auth/usrpwd``: its own credentials and the dictionary."""
        dictionary = self.folder / "dictionary.txt"
        _check_private(dictionary, "credentials dictionary")
        return {
            **load_credentials(self.folder / f"{ROUTER_USER}.json").usrpwd(),
            "dictionary_file": str(dictionary),
        }

    def remove(self) -> None:
        """Delete the folder if this object made it."""
        if self.owned:
            shutil.rmtree(self.folder, ignore_errors=True)


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
