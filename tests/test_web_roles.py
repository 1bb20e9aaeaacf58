"""``labflux serve``'s people: named tokens with roles in a users file (hashed, mode 0600, each
token shown once), what each role may do (an observer sees, an operator confirms and stops, an
admin starts and resumes), the confirmation and the actions log naming who, and a campaign's
timetable of visits as its runner wrote it, on the list page's API."""

from __future__ import annotations

import hashlib
import json
import os
import stat
from pathlib import Path

import pytest

pytest.importorskip("starlette", reason="labflux[web] is not installed")
pytest.importorskip("httpx", reason="httpx (the test extra) is not installed")

import warnings  # noqa: E402

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from starlette.testclient import TestClient  # noqa: E402

from conftest import run_labflux  # noqa: E402
from labflux.store.confirm import read_confirmation  # noqa: E402
from labflux.store.records import OperatorConfirmed  # noqa: E402
from labflux.web.app import create_app  # noqa: E402

#: The served folder's actions log (``labflux.web.actions.ACTIONS_LOG_NAME``: the name a user reads in the docs).
ACTIONS_LOG_NAME = ".labflux-serve-actions.jsonl"

SHARED_TOKEN = "s4ar3d-" + "b" * 40


def _add(users_file: Path, name: str, role: str) -> str:
    """``labflux serve --add-user``: the token it printed (once)."""
    res = run_labflux("serve", "--add-user", name, "--role", role, "--users-file", users_file)
    assert res.returncode == 0, res.stderr
    tokens = [line.strip() for line in res.stdout.splitlines() if line.startswith("    ")]
    assert len(tokens) == 1, res.stdout
    return tokens[0]


def _client(runs: Path, users_file: Path, allow_operator: bool = False) -> TestClient:
    app = create_app([runs], SHARED_TOKEN, 8765, allow_operator, users_file=users_file)
    return TestClient(app, base_url="http://127.0.0.1:8765")


def _bearer(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


# -- the users file ---------------------------------------------------------------------------------
def test_a_new_user_s_token_is_shown_once_and_only_its_hash_is_kept_in_a_private_file(tmp_path):
    users_file = tmp_path / "conf" / "users.json"
    token = _add(users_file, "ada", "operator")
    assert len(token) >= 43  # 256 random bits
    text = users_file.read_text()
    assert token not in text
    assert hashlib.sha256(token.encode()).hexdigest() in text
    assert stat.S_IMODE(users_file.stat().st_mode) == 0o600
    listed = run_labflux("serve", "--list-users", "--users-file", users_file)
    assert listed.returncode == 0 and listed.stdout.split() == ["ada", "operator"]
    assert token not in listed.stdout and hashlib.sha256(token.encode()).hexdigest() not in listed.stdout
    again = run_labflux("serve", "--add-user", "ada", "--role", "admin", "--users-file", users_file)
    assert again.returncode == 2 and "already" in again.stderr and "Traceback" not in again.stderr
    assert token not in again.stdout + again.stderr  # shown once: never again


@pytest.mark.parametrize(
    "args, says",
    [
        (["--add-user", "bob", "--role", "superuser"], "--role 'superuser': must be one of observer, operator, admin"),
        (["--add-user", "bob"], "give its --role"),
        (["--add-user", "../bob", "--role", "observer"], "a name is 1-64 of"),
        (["--add-user", "shared", "--role", "admin"], "the server's own token"),
        (["--remove-user", "nobody"], "no such user"),
        (["--role", "admin"], "--role goes with --add-user"),
    ],
)
def test_bad_user_commands_are_one_line_and_exit_2(tmp_path, args, says):
    res = run_labflux("serve", *args, "--users-file", tmp_path / "users.json")
    assert res.returncode == 2, res.stdout + res.stderr
    assert says in res.stderr and len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert not (tmp_path / "users.json").exists()


def test_a_users_file_others_may_read_is_refused_by_every_command_and_by_the_server(tmp_path, runs):
    users_file = tmp_path / "users.json"
    _add(users_file, "ada", "observer")
    users_file.chmod(0o644)
    for args in (["--list-users"], ["--add-user", "bob", "--role", "observer"], [str(runs), "--port", "0"]):
        res = run_labflux("serve", *args, "--users-file", users_file, timeout=60)
        assert res.returncode == 2 and "others may read it (mode 644)" in res.stderr, (args, res.stderr)
        assert "Traceback" not in res.stderr


def test_a_removed_user_s_token_opens_nothing(tmp_path, runs):
    users_file = tmp_path / "users.json"
    token = _add(users_file, "ada", "observer")
    with _client(runs, users_file) as client:
        assert client.get("/api/me", headers=_bearer(token)).json() == {"name": "ada", "role": "observer", "may": []}
        assert run_labflux("serve", "--remove-user", "ada", "--users-file", users_file).returncode == 0
        assert client.get("/api/runs", headers=_bearer(token)).status_code == 401  # read again: gone
        assert client.get("/api/runs", headers=_bearer(SHARED_TOKEN)).status_code == 200


def test_the_users_file_defaults_beside_the_token_file_else_the_config_folder(tmp_path, monkeypatch):
    from labflux.web import users

    assert users.default_users_file(tmp_path / "t.token") == tmp_path.resolve() / users.USERS_FILE_NAME
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    assert users.default_users_file() == tmp_path / "xdg" / "labflux" / users.USERS_FILE_NAME
    monkeypatch.delenv("XDG_CONFIG_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert users.default_users_file() == tmp_path / "home" / ".config" / "labflux" / users.USERS_FILE_NAME


# -- what each role may do --------------------------------------------------------------------------
def _make_waiting(run_dir: Path, wait: int = 0) -> None:
    from journal_edits import hold_run_lock
    from labflux.store import RunStore

    store = RunStore.open_existing(run_dir)
    store.update_manifest(status="running")
    store.journal("resumed", first_step=3)
    store.journal("operator_waiting", step=3, wait=wait, kind="refill", message="Refill the vessel")
    store.close()
    hold_run_lock(run_dir)


def test_an_observer_gets_403_for_every_action_and_no_token_in_its_page(tmp_path, runs):
    users_file = tmp_path / "users.json"
    token = _add(users_file, "olga", "observer")
    run_id = next(p.name for p in runs.iterdir() if p.is_dir())
    _make_waiting(runs / run_id)
    (runs / "queue").mkdir()
    (runs / "queue" / "q.toml").write_text('name = "x"\n')
    with _client(runs, users_file, allow_operator=True) as client:
        for path, body in (
            (f"/api/runs/{run_id}/operator", {"wait": 0}),
            (f"/api/runs/{run_id}/stop", {}),
            (f"/api/runs/{run_id}/resume", {}),
            ("/api/queue/start", {"name": "q.toml"}),
        ):
            res = client.post(path, headers=_bearer(token), json=body)
            assert res.status_code == 403 and "olga is observer" in res.json()["error"], (path, res.text)
        page = client.get(f"/runs/{run_id}", headers=_bearer(token)).text
        assert token not in page and '"labflux-role" content="observer"' in page
    assert read_confirmation(runs / run_id, 0) is None
    assert not (runs / "queue" / ".q.toml.started.json").exists()


def test_an_operator_confirms_with_their_name_and_the_actions_log_says_who(tmp_path, runs):
    users_file = tmp_path / "users.json"
    token = _add(users_file, "ada", "operator")
    run_id = next(p.name for p in runs.iterdir() if p.is_dir())
    _make_waiting(runs / run_id)
    with _client(runs, users_file) as client:  # no --allow-operator: the named operator may
        assert token in client.get(f"/runs/{run_id}", headers=_bearer(token)).text  # the page sends it back
        # the cookie alone (a cross-site form) is not enough: the token must come in a header
        client.cookies.set("labflux_token_8765", token)
        assert client.post(f"/api/runs/{run_id}/operator", json={"wait": 0}).status_code == 403
        client.cookies.clear()
        res = client.post(f"/api/runs/{run_id}/operator", headers=_bearer(token), json={"wait": 0})
        assert res.status_code == 200 and res.json()["user"] == "ada"
        # an admin may not start what an operator may not either: the operator may not start
        assert client.post("/api/queue/start", headers=_bearer(token), json={"name": "x.toml"}).status_code == 403
    confirmed = read_confirmation(runs / run_id, 0)
    assert confirmed["by"] == "web" and confirmed["user"] == "ada"
    logged = [json.loads(line) for line in (runs / ACTIONS_LOG_NAME).read_text().splitlines()]
    assert [(a["who"], a["role"], a["action"], a["target"]) for a in logged] == [("ada", "operator", "confirm", run_id)]
    assert logged[0]["utc"].endswith("Z")
    # what the run journals of it (its OperatorConfirmed record), and an old line without a user
    record = OperatorConfirmed(3, 0, confirmed["by"], confirmed["address"], confirmed["user"])
    assert OperatorConfirmed.from_fields(record.fields()).user == "ada"
    assert OperatorConfirmed.from_fields({"step": 3, "wait": 0, "by": "console"}).user is None


def test_the_shared_token_keeps_its_meaning(tmp_path, runs):
    run_id = next(p.name for p in runs.iterdir() if p.is_dir())
    _make_waiting(runs / run_id)
    with _client(runs, tmp_path / "none.json") as client:  # an observer without --allow-operator
        res = client.post(f"/api/runs/{run_id}/operator", headers=_bearer(SHARED_TOKEN), json={"wait": 0})
        assert res.status_code == 403 and "--allow-operator" in res.json()["error"]
    with _client(runs, tmp_path / "none.json", allow_operator=True) as client:
        assert client.get("/api/me", headers=_bearer(SHARED_TOKEN)).json()["role"] == "operator"
        assert (
            client.post("/api/queue/start", headers=_bearer(SHARED_TOKEN), json={"name": "x.toml"}).status_code == 403
        )
        res = client.post(f"/api/runs/{run_id}/operator", headers=_bearer(SHARED_TOKEN), json={"wait": 0})
        assert res.status_code == 200
    assert read_confirmation(runs / run_id, 0)["user"] == "shared"


# -- a campaign's timetable -------------------------------------------------------------------------
CAMPAIGN = """name = "pair"
backend = "sim"
[[run]]
protocol = "quickstart"
repeats = 1
acquisition_s = 10
[[run]]
protocol = "quickstart"
repeats = 1
acquisition_s = 10
seed = 2
"""


@pytest.mark.timeout(300)
def test_a_campaign_writes_its_timetable_as_it_starts_and_the_page_lists_it_with_its_runs(tmp_path):
    path = tmp_path / "pair.toml"
    path.write_text(CAMPAIGN)
    served = tmp_path / "campaigns"
    res = run_labflux("campaign", "run", path, "--out", served, "--quiet", timeout=240)
    assert res.returncode == 0, res.stderr
    (folder,) = [p for p in served.iterdir() if p.is_dir()]
    table = json.loads((folder / "timetable.json").read_text())
    dry = run_labflux("campaign", "run", path, "--dry-run")
    assert dry.returncode == 0
    for line in [*table["runs"], table["campaign"], *table["visits"]]:
        assert line in dry.stdout  # the dry run's own lines
    assert table["schema"] == 1 and table["visits"] and table["summary"]
    with TestClient(create_app([served], SHARED_TOKEN, 8765), base_url="http://127.0.0.1:8765") as client:
        (shown,) = client.get("/api/campaigns", headers=_bearer(SHARED_TOKEN)).json()["campaigns"]
        # the campaign's runs are the served folder's runs too: listed, each with its page (to stop it)
        listed = {r["id"] for r in client.get("/api/runs", headers=_bearer(SHARED_TOKEN)).json()["runs"]}
        assert listed == {p.name for p in (folder / "runs").iterdir()} and len(listed) == 2
        for run_id in listed:
            assert client.get(f"/api/runs/{run_id}", headers=_bearer(SHARED_TOKEN)).json()["status"] == "complete"
    assert shown["id"] == folder.name and shown["status"] == "complete" and shown["resume_command"] is None
    assert [(r["index"], r["status"]) for r in shown["runs"]] == [(0, "complete"), (1, "complete")]
    assert {r["run_id"] for r in shown["runs"]} == listed
    assert shown["timetable"]["visits"] == table["visits"]
    assert str(tmp_path) not in json.dumps(shown)  # no path of the server


def test_a_stopped_campaign_is_offered_to_resume_and_an_observer_may_not(tmp_path):
    served = tmp_path / "served"
    folder = served / "pair-20261225-000000"
    folder.mkdir(parents=True)
    lines = [
        {
            "event": "campaign_started",
            "utc": "2026-12-25T00:00:00+00:00",
            "name": "pair",
            "sha256": "x",
            "source": "pair.toml",
            "runs": ["/p/quickstart.toml"],
            "pid": 2**22 + 12345,
        },
        {"event": "run_starting", "utc": "2026-12-25T00:00:01+00:00", "index": 0, "protocol": "/p/quickstart.toml"},
    ]
    (folder / "campaign.jsonl").write_text("".join(json.dumps(e) + "\n" for e in lines))
    users_file = tmp_path / "users.json"
    token = _add(users_file, "olga", "observer")
    with _client(served, users_file) as client:
        (shown,) = client.get("/api/campaigns", headers=_bearer(token)).json()["campaigns"]
        assert shown["status"] == "stopped" and "--resume" in shown["resume_command"]
        assert shown["runs"] == [{"index": 0, "protocol": "quickstart", "run_id": None, "status": "starting"}]
        assert shown["timetable"] is None  # started before labflux wrote one: said on the page
        res = client.post(f"/api/campaigns/{folder.name}/resume", headers=_bearer(token), json={})
        assert res.status_code == 403
    assert os.listdir(folder) == ["campaign.jsonl"]


def test_opening_another_person_s_address_in_the_same_browser_signs_in_as_them(tmp_path, runs):
    users_file = tmp_path / "users.json"
    observer, operator = _add(users_file, "olga", "observer"), _add(users_file, "ada", "operator")
    with _client(runs, users_file) as client:
        client.cookies.set("labflux_token_8765", observer)
        res = client.get(f"/?token={operator}", follow_redirects=False)
        assert res.status_code == 303 and f"labflux_token_8765={operator}" in res.headers["set-cookie"]
        client.cookies.set("labflux_token_8765", operator)
        assert client.get("/api/me").json()["name"] == "ada"
        # a header and a cookie that differ are still two values: refused
        assert client.get("/api/me", headers=_bearer(observer)).status_code == 400


# -- the users file and the book of tokens, in process (what the commands and the server above use) ---
def _write_json(path: Path, data) -> None:
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    path.chmod(0o600)


def test_the_users_file_keeps_one_hash_a_user_and_is_replaced_whole(tmp_path):
    from labflux.errors import UserError
    from labflux.web import users

    path = tmp_path / "conf" / "users.json"
    assert users.read_users(path) == [] and users.list_users(path) == []
    token = users.add_user(path, "ada", "operator")
    (kept,) = users.read_users(path)
    assert kept["name"] == "ada" and kept["role"] == "operator" and kept["sha256"] == users.token_hash(token)
    assert kept["sha256"] == hashlib.sha256(token.encode()).hexdigest() and token not in path.read_text()
    assert json.loads(path.read_text())["schema"] == users.USERS_SCHEMA == 1
    assert len(kept["created_utc"]) == 20 and kept["created_utc"].endswith("Z")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    with pytest.raises(UserError, match="--add-user ada: already in"):
        users.add_user(path, "ada", "admin")
    other = users.add_user(path, "bob", "admin")
    assert other != token and users.list_users(path) == [("ada", "operator"), ("bob", "admin")]
    users.remove_user(path, "ada")
    assert users.list_users(path) == [("bob", "admin")]
    with pytest.raises(UserError, match="--remove-user ada: no such user"):
        users.remove_user(path, "ada")
    assert [p.name for p in path.parent.iterdir()] == ["users.json"]  # written aside, then renamed
    for name in ("a" * 64, "A.b_c-9"):
        assert users.check_name(name) == name
    for bad in ("a" * 65, "-x", ".x", "", "a/b", users.SHARED):
        with pytest.raises(UserError, match="a name is 1-64 of") as refused:
            users.check_name(bad)
        assert ("the server's own token" in str(refused.value)) == (bad == users.SHARED)
    with pytest.raises(UserError, match="'shared' is the server's own token"):
        users.check_name("shared")
    with pytest.raises(UserError, match="--role 'root': must be one of observer, operator, admin"):
        users.check_role("root")


@pytest.mark.parametrize(
    "content, says",
    [
        ("not json", "not a labflux users file"),
        ({"schema": 2, "users": []}, "schema 1 with a list of users"),
        ({"schema": 1, "users": {}}, "schema 1 with a list of users"),
        ([], "schema 1 with a list of users"),
        ({"schema": 1, "users": [{"name": "x", "role": "king", "sha256": "0" * 64}]}, "a user entry is damaged"),
        ({"schema": 1, "users": [{"name": "x", "role": "admin", "sha256": "0" * 63}]}, "a user entry is damaged"),
        ({"schema": 1, "users": [{"name": "x", "role": "admin", "sha256": "G" * 64}]}, "a user entry is damaged"),
        ({"schema": 1, "users": [{"name": 7, "role": "admin", "sha256": "0" * 64}]}, "a user entry is damaged"),
        ({"schema": 1, "users": [{"name": "x", "role": "admin", "sha256": 7}]}, "a user entry is damaged"),
        ({"schema": 1, "users": ["x"]}, "a user entry is damaged"),
    ],
)
def test_a_damaged_users_file_is_refused_in_one_line(tmp_path, content, says):
    from labflux.errors import UserError
    from labflux.web import users

    path = tmp_path / "users.json"
    _write_json(path, content)
    with pytest.raises(UserError, match=says) as refused:
        users.read_users(path)
    assert str(refused.value).startswith(f"--users-file {path}: ") and "\n" not in str(refused.value)


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o620, 0o660])
def test_a_users_file_others_may_read_or_write_is_refused_naming_its_mode(tmp_path, mode):
    from labflux.errors import UserError
    from labflux.web import users

    path = tmp_path / "users.json"
    users.add_user(path, "ada", "observer")
    path.chmod(mode)
    with pytest.raises(UserError, match=f"others may read it \\(mode {mode:o}\\); chmod 600 it"):
        users.read_users(path)
    path.chmod(0o600)
    assert users.list_users(path) == [("ada", "observer")]


def test_a_users_file_that_is_a_link_or_a_folder_is_refused(tmp_path):
    from labflux.errors import UserError
    from labflux.web import users

    real = tmp_path / "real.json"
    _write_json(real, {"schema": 1, "users": []})
    (tmp_path / "link.json").symlink_to(real)
    (tmp_path / "folder.json").mkdir()
    for name in ("link.json", "folder.json"):
        with pytest.raises(UserError, match="not a regular file"):
            users.read_users(tmp_path / name)
    assert users.read_users(real) == []


def test_the_book_knows_the_shared_token_and_each_user_and_reads_the_file_again_when_it_changes(tmp_path):
    from labflux.web import users

    path = tmp_path / "users.json"
    ada = users.add_user(path, "ada", "operator")
    book = users.UserBook(SHARED_TOKEN, path=path)
    assert book.who(None) is None and book.who("") is None and book.who("x" * 43) is None
    assert book.who(SHARED_TOKEN) == users.Identity("shared", "observer")
    assert book.who(ada) == users.Identity("ada", "operator") and book.roles() == {"observer", "operator"}
    bob = users.add_user(path, "bob", "admin")  # added while serving: known at once
    assert book.who(bob) == users.Identity("bob", "admin")
    path.write_text("damaged")  # damaged while serving: the users read last stay
    assert book.who(ada) == users.Identity("ada", "operator")
    assert users.UserBook(SHARED_TOKEN, "operator").who(SHARED_TOKEN) == users.Identity("shared", "operator")
    assert users.UserBook(SHARED_TOKEN).who(ada) is None  # no users file: the shared token alone
    observer, operator, admin = (users.Identity("x", r) for r in users.ROLES)
    assert not any(observer.may(a) for a in (users.CONFIRM, users.STOP, users.START, users.RESUME))
    assert operator.may(users.CONFIRM) and operator.may(users.STOP)
    assert not operator.may(users.START) and not operator.may(users.RESUME)
    assert all(admin.may(a) for a in (users.CONFIRM, users.STOP, users.START, users.RESUME))
    assert not users.Identity("x", "king").may(users.CONFIRM)
