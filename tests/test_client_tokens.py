"""Every client command finds its token the same way: ``--token``, then ``PHAROS_TOKEN``, then
``PHAROS_ADMIN_TOKEN``, then ``.pharos/admin-token``; and says what to do when there is none."""

from __future__ import annotations

import pytest
import typer

from clients.cli import resolve_token


@pytest.fixture
def here(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("PHAROS_TOKEN", raising=False)
    monkeypatch.delenv("PHAROS_ADMIN_TOKEN", raising=False)
    return tmp_path


def test_the_order_option_environment_file(here, monkeypatch):
    (here / ".pharos").mkdir()
    (here / ".pharos" / "admin-token").write_text("from-file\n")
    assert resolve_token(None) == "from-file"
    monkeypatch.setenv("PHAROS_ADMIN_TOKEN", "admin-env")
    assert resolve_token(None) == "admin-env"
    monkeypatch.setenv("PHAROS_TOKEN", "token-env")
    assert resolve_token(None) == "token-env"
    assert resolve_token("given") == "given"


def test_no_token_says_where_to_put_one(here):
    with pytest.raises(typer.BadParameter, match="PHAROS_TOKEN"):
        resolve_token(None)


@pytest.mark.parametrize("command", ["fleet", "pedestrians", "bridge", "uav"])
def test_each_client_command_takes_the_token_from_the_environment(command):
    from typer.testing import CliRunner

    from pharos.cli import app

    out = CliRunner().invoke(app, [command, "--help"], env={"COLUMNS": "200"}).output
    assert "$PHAROS_TOKEN, $PHAROS_ADMIN_TOKEN, then .pharos/admin-token" in out
