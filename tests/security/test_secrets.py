"""`rollmap secrets` and the credential files: private, idempotent, strict; rotation and revocation
take effect at the next router start (proved with a real router and real rejected clients)."""

from __future__ import annotations

import shutil
import stat

import pytest
import zenoh

from rollmap.cli import main
from rollmap.supervisor import Child, free_tcp_port, rollmap_command
from services.security import CredentialsError, SecretsLayout, acl_config, read_users
from services.zenoh_config import client_config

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
    path.write_text("mapper:pw\n# comment\nrobot.r1\n")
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
