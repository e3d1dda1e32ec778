"""The ingest server's config file and device tokens (trainer/ingest/config.py, tokens.py; `python -m
app.serve`): the example config, bad configs in one line, a new token printed once."""
from __future__ import annotations

import subprocess
import sys

import pytest

from tests.conftest import REPO
from trainer.ingest.config import load_server_config
from trainer.ingest.tokens import new_token_text, token_hash
from yamlconfig import ConfigError


def test_the_example_config_loads_and_its_test_token_is_the_documented_one():
    config = load_server_config(REPO / "configs" / "server.yaml")
    assert config.host == "127.0.0.1" and config.store == REPO / "server-store"
    assert [t.device for t in config.tokens] == ["local-test"]
    assert config.tokens[0].sha256 == token_hash("dw_local-test-token-not-a-secret")


@pytest.mark.parametrize("text,where", [
    ("tokens:\n  - {device: a, sha256: nothex}\n", "tokens[0].sha256"),
    ("tokens:\n  - {device: a/b, sha256: " + "a" * 64 + "}\n", "tokens[0].device"),
    ("port: 0\n", "port"),
    ("stor: x\n", "stor"),
])
def test_a_bad_config_is_one_line_naming_the_field(tmp_path, text, where):
    path = tmp_path / "server.yaml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_server_config(path)
    assert where in str(info.value) and "\n" not in str(info.value)
    r = subprocess.run([sys.executable, "-m", "app.serve", "--config", str(path)], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and where in r.stderr


def test_new_token_prints_a_token_once_with_its_config_line():
    r = subprocess.run([sys.executable, "-m", "app.serve", "--new-token", "mini-pc-07"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    token = r.stdout.split("config): ", 1)[1].split()[0]
    assert token.startswith("dw_") and len(token) > 40
    assert f'{{device: mini-pc-07, sha256: "{token_hash(token)}"}}' in r.stdout
    assert new_token_text("x") != new_token_text("x")


def test_new_viewer_token_prints_a_dashboard_login_line_that_the_server_config_accepts(tmp_path):
    r = subprocess.run([sys.executable, "-m", "app.serve", "--new-viewer-token", "maria"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    token = r.stdout.split("password): ", 1)[1].split()[0]
    line = f'  - {{name: maria, sha256: "{token_hash(token)}"}}'
    assert line in r.stdout.splitlines()
    cfg = tmp_path / "server.yaml"
    cfg.write_text(f"store: store\nviewers:\n{line}\n")
    assert [(v.name, v.sha256) for v in load_server_config(cfg).viewers] == [("maria", token_hash(token))]
