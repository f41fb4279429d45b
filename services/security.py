"""Fleet credentials and the Zenoh access-control rules derived from them (no Zenoh import here).

Who is who is decided by Zenoh user/password authentication: the router holds a dictionary file
(``zenoh-users.txt``, one ``user:password`` line per principal) and refuses any session that does
not present a listed pair, so an unauthenticated client cannot even open a session. Users are named
by role: ``mapper``, ``api`` and ``robot.<robot_id>`` (a ``.`` never occurs in a robot id, so a robot
can never be named like a service, nor one robot like another).

The router's access control is built from the usernames in that same file (`acl_config`), so adding
a robot is one ``rollmap secrets init --robots ...`` and a router restart. The rules, default deny:

- robot R: put/delete/liveliness tokens only under ``rollmap/robots/R/**``, and receives its own
  acknowledgements on ``rollmap/map/ack/R``; it declares no queryable and answers no query;
- mapper: subscribes to every robot's observations and liveliness, declares the queryables under
  ``rollmap/map/q/**`` and publishes ``rollmap/map/**``;
- api: queries ``rollmap/map/q/**`` and subscribes to the robots' poses, status, observations and
  liveliness and to the map updates; it publishes nothing;
- nobody but the mapper may declare a queryable on (or reply under) ``rollmap/map/q/**``.

On disk (`write_fleet_secrets`, every file mode 0600 in a 0700 directory):
``zenoh-users.txt`` (router only), ``mapper.cred``, ``api.cred``, ``robots/<robot_id>.cred`` (each one
``user:password`` line) and ``api-token`` (the HTTP API's bearer token for state-changing requests).
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from schemas import keys

SERVICE_USERS = ("mapper", "api")
"""Zenoh users of the fleet's services; robots are ``robot.<robot_id>``."""
ROBOT_USER_PREFIX = "robot."
PASSWORD_BYTES = 32
"""Entropy of every generated password and token (256 bits, URL-safe base64: no ``:`` in it)."""

USERS_FILE = "zenoh-users.txt"
API_TOKEN_FILE = "api-token"
ROBOTS_DIR = "robots"

ROBOT_MESSAGES = ["put", "delete", "liveliness_token"]
"""What a robot may send into the router, all under its own key space."""


class CredentialsError(ValueError):
    """A credentials or dictionary file that cannot be used; the message names file and line."""


@dataclass(frozen=True)
class Credential:
    user: str
    password: str

    def line(self) -> str:
        return f"{self.user}:{self.password}"


def robot_user(robot_id: str) -> str:
    return ROBOT_USER_PREFIX + keys.check_robot_id(robot_id)


def robot_of_user(user: str) -> str | None:
    """The robot id a ``robot.<id>`` user stands for, else None."""
    if not user.startswith(ROBOT_USER_PREFIX):
        return None
    robot_id = user[len(ROBOT_USER_PREFIX):]
    return robot_id if keys.valid_robot_id(robot_id) else None


def check_user(user: str) -> str:
    if user in SERVICE_USERS or robot_of_user(user) is not None:
        return user
    raise CredentialsError(
        f"user {user!r} is neither a service ({', '.join(SERVICE_USERS)}) nor robot.<robot_id> "
        f"with the robot id matching {keys.ROBOT_ID_PATTERN}"
    )


def new_secret() -> str:
    return secrets.token_urlsafe(PASSWORD_BYTES)


def parse_credential_lines(text: str, source: str, *, comments: bool = True) -> list[Credential]:
    """``user:password`` lines, read the way Zenoh 1.10 reads its dictionary file, so that the
    users rollmap builds its access control for are the ones Zenoh authenticates: split at the first
    ``:``, whitespace around user and password dropped, blank lines skipped (measured: Zenoh accepts
    ``mapper : pw`` as ``mapper``/``pw`` and skips blank lines). Zenoh refuses a line without ``:``
    ("invalid format"), so a ``#`` comment stops the router: ``comments=False`` (the users file, which
    Zenoh reads itself) refuses them here with the line named; a credentials file, read only by
    rollmap, may hold them. A user listed twice is refused (Zenoh would silently keep the last)."""
    out: list[Credential] = []
    seen: set[str] = set()
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            if comments:
                continue
            raise CredentialsError(f"{source}, line {number}: a comment, but Zenoh reads this file itself and "
                                   f"accepts only user:password lines")
        user, sep, password = (part.strip() for part in line.partition(":"))
        if not sep or not user or not password:
            raise CredentialsError(f"{source}, line {number}: expected user:password")
        try:
            check_user(user)
        except CredentialsError as exc:
            raise CredentialsError(f"{source}, line {number}: {exc}") from None
        if user in seen:
            raise CredentialsError(f"{source}, line {number}: user {user!r} listed twice")
        seen.add(user)
        out.append(Credential(user, password))
    return out


def _read(path: Path, what: str) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except OSError as exc:
        raise CredentialsError(f"{path}: cannot read {what} ({exc.strerror})") from exc


def read_credential(path: str | Path) -> Credential:
    """A per-service credentials file: exactly one ``user:password`` line."""
    path = Path(path)
    found = parse_credential_lines(_read(path, "credentials"), str(path))
    if len(found) != 1:
        raise CredentialsError(f"{path}: expected exactly one user:password line, found {len(found)}")
    return found[0]


def read_users(path: str | Path) -> list[Credential]:
    """The router's dictionary file (no comments: Zenoh reads it too, see `parse_credential_lines`)."""
    path = Path(path)
    users = parse_credential_lines(_read(path, "the Zenoh users file"), str(path), comments=False)
    if not users:
        raise CredentialsError(f"{path}: no user:password line (run `rollmap secrets init`)")
    return users


# ---- access control ------------------------------------------------------------------------------

def _rule(rule_id: str, messages: list[str], flows: list[str], key_exprs: list[str]) -> dict:
    return {"id": rule_id, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": key_exprs}


def robot_rules(robot_id: str) -> list[dict]:
    """Robot R's own key space: ``rollmap/robots/R/**`` plus the ack key the mapper answers on."""
    own = f"{keys.PREFIX}/robots/{keys.check_robot_id(robot_id)}"
    space = [f"{own}/**"]
    ack = keys.ack_key(robot_id)
    return [
        _rule(f"robot-{robot_id}-send", ROBOT_MESSAGES, ["ingress"], space),
        # who subscribes to robots' keys (else the robot's session filters its puts out as unwanted)
        _rule(f"robot-{robot_id}-interest", ["declare_subscriber", "declare_liveliness_subscriber"], ["egress"],
              [f"{keys.PREFIX}/robots/**"]),
        # its own liveliness, as a container healthcheck run with its credentials asks for it
        _rule(f"robot-{robot_id}-self", ["liveliness_query", "declare_liveliness_subscriber"], ["ingress"], space),
        _rule(f"robot-{robot_id}-self-recv", ["liveliness_token", "reply"], ["egress"], space),
        # its acknowledgements: it may listen on its ack key, only the mapper publishes there
        _rule(f"robot-{robot_id}-ack", ["declare_subscriber"], ["ingress"], [ack]),
        _rule(f"robot-{robot_id}-ack-recv", ["put"], ["egress"], [ack]),
    ]


def mapper_rules() -> list[dict]:
    robots = f"{keys.PREFIX}/robots/**"
    return [
        _rule("mapper-ingest", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
              ["ingress"], [robots]),
        _rule("mapper-ingest-recv", ["put", "delete", "liveliness_token"], ["egress"], [robots]),
        _rule("mapper-serve", ["declare_queryable", "reply", "put", "delete"], ["ingress"],
              [f"{keys.PREFIX}/map/**"]),
        _rule("mapper-serve-recv", ["query", "declare_subscriber"], ["egress"], [f"{keys.PREFIX}/map/**"]),
        # its own queryables, as a container healthcheck run with its credentials asks them
        _rule("mapper-self-check", ["query"], ["ingress"], [f"{keys.PREFIX}/map/q/**"]),
        _rule("mapper-self-check-recv", ["reply"], ["egress"], [f"{keys.PREFIX}/map/q/**"]),
    ]


def api_rules() -> list[dict]:
    watched = [keys.robot_wildcard(kind) for kind in ("pose", "status", "observation")]
    return [
        _rule("api-query", ["query"], ["ingress"], [f"{keys.PREFIX}/map/q/**"]),
        _rule("api-query-recv", ["reply", "declare_queryable"], ["egress"], [f"{keys.PREFIX}/map/q/**"]),
        _rule("api-watch", ["declare_subscriber"], ["ingress"], [*watched, keys.MAP_UPDATES]),
        _rule("api-watch-recv", ["put", "delete"], ["egress"], [*watched, keys.MAP_UPDATES]),
        _rule("api-alive", ["declare_liveliness_subscriber", "liveliness_query"], ["ingress"], [keys.ALIVE_WILDCARD]),
        _rule("api-alive-recv", ["liveliness_token"], ["egress"], [keys.ALIVE_WILDCARD]),
    ]


def acl_config(users: Iterable[str]) -> dict:
    """The router's ``access_control`` section for these usernames (default deny)."""
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []

    def grant(subject_id: str, user: str, granted: list[dict]) -> None:
        rules.extend(granted)
        subjects.append({"id": subject_id, "usernames": [user]})
        policies.append({"rules": [r["id"] for r in granted], "subjects": [subject_id]})

    for user in sorted(set(users)):
        check_user(user)
        robot_id = robot_of_user(user)
        if robot_id is not None:
            grant(f"robot-{robot_id}", user, robot_rules(robot_id))
        elif user == "mapper":
            grant("mapper", user, mapper_rules())
        else:
            grant("api", user, api_rules())
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# ---- files -----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SecretsLayout:
    """Where `write_fleet_secrets` keeps each file under one directory."""

    root: Path

    @property
    def users_file(self) -> Path:
        return self.root / USERS_FILE

    @property
    def api_token_file(self) -> Path:
        return self.root / API_TOKEN_FILE

    def credential_file(self, user: str) -> Path:
        robot_id = robot_of_user(user)
        if robot_id is not None:
            return self.root / ROBOTS_DIR / f"{robot_id}.cred"
        return self.root / f"{check_user(user)}.cred"

    def robot_credential_file(self, robot_id: str) -> Path:
        return self.credential_file(robot_user(robot_id))

    def existing_users(self) -> set[str]:
        """The users that have a credentials file here (the principals the users file is built from)."""
        services = {user for user in SERVICE_USERS if self.credential_file(user).exists()}
        robots_dir = self.root / ROBOTS_DIR
        robots = {robot_user(p.stem) for p in robots_dir.glob("*.cred") if keys.valid_robot_id(p.stem)} \
            if robots_dir.is_dir() else set()
        return services | robots


def write_private(path: Path, text: str) -> None:
    """Write ``text`` so that no other user can read it, ever: created 0600, replaced atomically."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, text.encode("utf-8"))
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def read_token(path: str | Path) -> str:
    """A token file: its one non-empty line."""
    path = Path(path)
    token = _read(path, "the token").strip()
    if not token or "\n" in token:
        raise CredentialsError(f"{path}: expected one non-empty line with the token")
    return token


def write_fleet_secrets(root: str | Path, robot_ids: Iterable[str], *, rotate: Iterable[str] | None = None,
                        rotate_api_token: bool = False) -> dict[str, list[str]]:
    """Create (or complete) the fleet's secrets under ``root``; existing secrets are kept.

    ``rotate``: users whose password is replaced (their old one stops working once the router
    restarts); each must already have a credentials file, else `CredentialsError` before anything
    is written: rotation never creates a principal, so a mistyped user (``robot.r11`` for
    ``robot.r1``) cannot add a valid login while the intended one stays unchanged. Returns
    ``{"created": [...], "rotated": [...], "kept": [...]}`` (users, plus ``api-token``). The users
    file is always rewritten from the per-user files, so it lists exactly the principals that have a
    credentials file.
    """
    layout = SecretsLayout(Path(root))
    layout.root.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(layout.root, 0o700)
    rotate = {check_user(u) for u in (rotate or ())}
    existing = layout.existing_users()
    if missing := rotate - existing:
        user = min(missing)  # the first of them named
        robot_id = robot_of_user(user)
        robots = "" if robot_id is None else f" --robots {robot_id}"
        raise CredentialsError(f"cannot rotate {user!r}: it has no credentials ({layout.credential_file(user)} "
                               f"does not exist); add it with `rollmap secrets init --dir {layout.root}{robots}`")
    wanted = set(SERVICE_USERS) | {robot_user(r) for r in robot_ids} | existing
    report: dict[str, list[str]] = {"created": [], "rotated": [], "kept": []}
    creds: list[Credential] = []
    for user in sorted(wanted):
        path = layout.credential_file(user)
        exists = path.exists()
        if exists and user not in rotate:
            cred = read_credential(path)
            if cred.user != user:
                raise CredentialsError(f"{path}: holds user {cred.user!r}, expected {user!r}")
            report["kept"].append(user)
        else:
            cred = Credential(user, new_secret())
            write_private(path, cred.line() + "\n")
            report["rotated" if exists else "created"].append(user)
        creds.append(cred)
    write_private(layout.users_file, "".join(c.line() + "\n" for c in creds))
    token_exists = layout.api_token_file.exists()
    if token_exists and not rotate_api_token:
        read_token(layout.api_token_file)
        report["kept"].append(API_TOKEN_FILE)
    else:
        write_private(layout.api_token_file, new_secret() + "\n")
        report["rotated" if token_exists else "created"].append(API_TOKEN_FILE)
    return report
