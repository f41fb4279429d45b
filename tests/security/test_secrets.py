"""`rollmap secrets` and the credential files: private, idempotent, strict; rotation and revocation
take effect at the next router start (proved with a real router and real rejected clients)."""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess

import pytest
import zenoh

from rollmap.cli import main
from rollmap.supervisor import Child, free_tcp_port, rollmap_command
from services.security import Credential, CredentialsError, SecretsLayout, acl_config, read_users, write_private
from services.zenoh_config import client_config, router_config

pytestmark = pytest.mark.timeout(120)


def mode(path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_init_is_private_and_idempotent(tmp_path, capsys):
    layout = SecretsLayout(tmp_path / "s")
    assert main(["secrets", "init", "--dir", str(layout.root), "--robots", "r1,r2"]) == 0
    files = [layout.users_file, layout.api_token_file, layout.credential_file("mapper"),
             layout.credential_file("api"), layout.robot_credential_file("r1"), layout.robot_credential_file("r2")]
    assert mode(layout.root) == 0o700 and all(mode(f) == 0o600 for f in files)
    before = {f: f.read_text() for f in files}
    assert main(["secrets", "init", "--dir", str(layout.root), "--robots", "r3"]) == 0
    kept = [f for f in files if f != layout.users_file]
    assert {f: f.read_text() for f in kept} == {f: before[f] for f in kept}
    assert set(before[layout.users_file].splitlines()) < set(layout.users_file.read_text().splitlines())
    assert [c.user for c in read_users(layout.users_file)] == ["api", "mapper", "robot.r1", "robot.r2", "robot.r3"]
    printed = capsys.readouterr().out
    assert all(c.password not in printed for c in read_users(layout.users_file))


def test_bad_users_file_names_file_and_line(tmp_path):
    path = tmp_path / "users.txt"
    path.write_text("mapper:pw\n\nrobot.r1\n")
    with pytest.raises(CredentialsError, match=r"users.txt, line 3: expected user:password"):
        read_users(path)
    path.write_text("mapper:pw\nrobot.Bad/Id:pw\n")
    with pytest.raises(CredentialsError, match=r"line 2: user 'robot.Bad/Id' is neither"):
        read_users(path)


def test_access_control_gives_each_robot_only_its_own_key_space():
    acl = acl_config(["mapper", "api", "robot.r1", "robot.r2"])
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    policy = {p["subjects"][0]: p["rules"] for p in acl["policies"]}
    sends = [rules[rid] for rid in policy["robot-r1"] if "ingress" in rules[rid]["flows"]]
    assert {k for r in sends for k in r["key_exprs"]} == {
        "rollmap/robots/r1/**", "rollmap/map/ack/r1"}
    queryable_grants = {p_subject for p_subject, ids in policy.items()
                        for rid in ids if "declare_queryable" in rules[rid]["messages"]
                        and "ingress" in rules[rid]["flows"]}
    assert queryable_grants == {"mapper"}


def can_open(endpoint: str, cred_file) -> bool:
    try:
        zenoh.open(client_config(endpoint, credentials_file=str(cred_file), wait_for_router=False)).close()
        return True
    except zenoh.ZError:
        return False


def test_rotation_and_revocation_take_effect_at_router_restart(tmp_path):
    layout = SecretsLayout(tmp_path / "s")
    assert main(["secrets", "init", "--dir", str(layout.root), "--robots", "r1,r2"]) == 0
    old_r1 = tmp_path / "old-r1.cred"
    shutil.copy(layout.robot_credential_file("r1"), old_r1)
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    argv = rollmap_command("router", "--listen", endpoint, "--zenoh-users", str(layout.users_file))
    router = Child("router", argv, tmp_path / "router-1.log").start()
    try:
        router.wait_tcp(port)
        assert can_open(endpoint, old_r1) and can_open(endpoint, layout.robot_credential_file("r2"))
    finally:
        router.stop(timeout_s=10.0)
    assert main(["secrets", "rotate", "--dir", str(layout.root), "--users", "robot.r1"]) == 0
    layout.robot_credential_file("r2").unlink()
    revoked_r2 = tmp_path / "r2.cred"
    assert main(["secrets", "init", "--dir", str(layout.root)]) == 0
    router = Child("router", argv, tmp_path / "router-2.log").start()
    try:
        router.wait_tcp(port)
        assert can_open(endpoint, layout.robot_credential_file("r1"))
        assert not can_open(endpoint, old_r1)
        assert "robot.r2" not in [c.user for c in read_users(layout.users_file)]
        revoked_r2.write_text(old_r1.read_text().replace("robot.r1", "robot.r2"))
        assert not can_open(endpoint, revoked_r2)
    finally:
        router.stop(timeout_s=10.0)


USERS_FILES = {
    # name: (text, what Zenoh 1.10's router makes of it: {user: password}, or None when it refuses the file)
    "one pair a line": ("mapper:pw1\nrobot.r1:pw2\n", {"mapper": "pw1", "robot.r1": "pw2"}),
    "blank lines and spaces": ("\nmapper : pw1\n\n  robot.r1:pw2  \n", {"mapper": "pw1", "robot.r1": "pw2"}),
    "a comment": ("# the fleet\nmapper:pw1\n", None),
    "no colon": ("mapper:pw1\nrobot.r1\n", None),
    "empty password": ("mapper:\n", None),
}


@pytest.mark.parametrize("text, zenoh_users", USERS_FILES.values(), ids=list(USERS_FILES))
def test_users_file_is_read_as_zenoh_reads_it(tmp_path, text, zenoh_users):
    """rollmap builds the access control from its own reading of the users file, and a real Zenoh
    router reads the same file for authentication: rollmap must refuse (naming the line) every file
    the router refuses, and read the others as the router does, or the router would not start."""
    path = tmp_path / "zenoh-users.txt"
    path.write_text(text)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    config = router_config(endpoint)
    config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(path)))  # not rollmap's check
    if zenoh_users is None:
        with pytest.raises(CredentialsError, match=r"zenoh-users.txt, line \d+: "):
            read_users(path)
        with pytest.raises(zenoh.ZError, match="Invalid user-password dictionary file"):
            zenoh.open(config)
        return
    users = read_users(path)
    assert {c.user: c.password for c in users} == zenoh_users
    with zenoh.open(config):
        for cred in users:
            cred_file = tmp_path / f"{cred.user}.cred"
            write_private(cred_file, cred.line() + "\n")
            assert can_open(endpoint, cred_file)
        write_private(cred_file, Credential(cred.user, cred.password + "x").line())
        assert not can_open(endpoint, cred_file)


def test_rotate_never_creates_a_user(tmp_path, capsys):
    root = tmp_path / "s"
    assert main(["secrets", "init", "--dir", str(root), "--robots", "r1,r2"]) == 0
    before = {p: p.read_bytes() for p in root.rglob("*") if p.is_file()}
    capsys.readouterr()
    for users in ("robot.r11", "robot.r1,robot.r11"):  # a typo, alone or beside a real user: nothing rotates
        assert main(["secrets", "rotate", "--dir", str(root), "--users", users]) == 2
        err = capsys.readouterr().err
        assert "'robot.r11'" in err and f"rollmap secrets init --dir {root} --robots r11" in err
        assert {p: p.read_bytes() for p in root.rglob("*") if p.is_file()} == before


def start_cli(argv: list[str], env: dict[str, str]) -> subprocess.Popen:
    """A real ``rollmap`` process, without the caller's Zenoh and API settings; output in one pipe."""
    clean = {k: v for k, v in os.environ.items() if not k.startswith(("ROLLMAP_ZENOH_", "ROLLMAP_API_"))}
    return subprocess.Popen(rollmap_command(*argv), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=clean | env)


def test_unusable_secrets_files_are_one_line_errors(tmp_path):
    """Every command that reads a secrets file says in one line which file and line is wrong, exit 2,
    as `rollmap robot` did: the router, mapper, api and `up --secure` printed a traceback."""
    bad = tmp_path / "bad.cred"
    write_private(bad, "robot.r1\n")
    commented = tmp_path / "users.txt"
    write_private(commented, "# the fleet\nmapper:pw\n")
    data = tmp_path / "fleet"
    assert main(["secrets", "init", "--dir", str(data / "secrets")]) == 0
    write_private(data / "secrets" / "api.cred", "garbage\n")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    cases = [
        (["router", "--listen", endpoint, "--zenoh-users", str(tmp_path / "none" / "u.txt")], {},
         f"{tmp_path / 'none' / 'u.txt'}: cannot read"),
        (["router", "--listen", endpoint, "--zenoh-users", str(commented)], {}, f"{commented}, line 1: "),
        (["mapper", "--connect", endpoint, "--db", str(tmp_path / "m.sqlite"), "--zenoh-credentials", str(bad)], {},
         f"{bad}, line 1: expected user:password"),
        (["api", "--connect", endpoint, "--zenoh-credentials", str(bad)], {}, f"{bad}, line 1: expected user:password"),
        (["api", "--connect", endpoint], {"ROLLMAP_API_TOKEN_FILE": str(tmp_path / "none")},
         f"ROLLMAP_API_TOKEN_FILE: {tmp_path / 'none'}: cannot read"),
        (["up", "--secure", "--data-dir", str(data), "--robots", "1", "--router-port", str(free_tcp_port()),
          "--api-port", str(free_tcp_port()), "--duration", "1"], {},
         f"{data / 'secrets' / 'api.cred'}, line 1: expected user:password"),
    ]
    procs = [start_cli(argv, env) for argv, env, _ in cases]  # at once: each spends its ~2 s importing
    try:
        for proc, (argv, _, named) in zip(procs, cases):
            lines = proc.communicate(timeout=60)[0].splitlines()
            assert (proc.returncode, len(lines)) == (2, 1), (argv, lines)
            assert lines[0].startswith(f"rollmap {argv[0]}: ") and named in lines[0], (argv, lines)
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
