"""The uploader's config (uploader/config.py): bad values and token files refused in one line, and
`dexwild upload` on a rig config without an upload: section."""
from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import pytest

from tests.conftest import REPO
from tests.upload_helpers import upload_config as config
from uploader.backoff import Backoff
from uploader.config import TokenError, TokenFile, UploadConfig, read_token
from yamlconfig import ConfigError, ConfigValueError, load_yaml_dataclass


def test_config_refuses_bad_values_in_one_line(tmp_path):
    good = config(tmp_path, "http://127.0.0.1:1")
    for change, field in [(dict(chunk_mib=0), "chunk_mib"), (dict(server_url="ftp://x"), "server_url"),
                          (dict(server_url="http://ingest.lab.example"), "server_url"),
                          (dict(backoff_max_s=0.01, backoff_base_s=1), "backoff_max_s"),
                          (dict(bandwidth_limit_mbps=0.0), "bandwidth_limit_mbps")]:
        with pytest.raises(ConfigValueError) as info:
            replace(good, **change).validate()
        assert info.value.field == field and "\n" not in str(info.value)
    replace(good, server_url="http://ingest.lab.example", allow_insecure_http=True).validate()
    yaml = tmp_path / "up.yaml"
    yaml.write_text("server_url: https://ingest.lab.example\ntoken_file: token\nchunk_mib: 5000\n")
    with pytest.raises(ConfigError, match=r"up.yaml:3: chunk_mib: must be between 1 and 1024"):
        load_yaml_dataclass(UploadConfig, yaml)


def test_token_file_must_exist_hold_one_token_and_be_private(tmp_path):
    path = tmp_path / "token"
    with pytest.raises(TokenError, match="does not exist"):
        read_token(path)
    path.write_text("dw_secret\n")
    path.chmod(0o644)
    with pytest.raises(TokenError, match="chmod 600"):
        read_token(path)
    path.chmod(0o600)
    assert read_token(path) == "dw_secret"
    path.write_text("two tokens\n")
    with pytest.raises(TokenError, match="one token"):
        read_token(path)


def test_the_token_file_is_read_again_only_when_it_changes_or_when_asked(tmp_path):
    path = tmp_path / "token"
    path.write_text("dw_first\n")
    path.chmod(0o600)
    tokens = TokenFile(path)
    assert tokens.read() == "dw_first" and tokens.read_if_changed() is None
    path.write_text("dw_second-one\n")  # another size: changed
    assert tokens.read_if_changed() == "dw_second-one" and tokens.read_if_changed() is None
    tokens.forget()
    assert tokens.read_if_changed() == "dw_second-one"
    path.write_text("two tokens now\n")
    with pytest.raises(TokenError, match="one token"):
        tokens.read_if_changed()
    path.unlink()
    assert tokens.read_if_changed() is None  # cannot be looked at: unchanged, the token in use stays


def test_backoff_doubles_with_jitter_up_to_its_cap_and_honours_retry_after():
    b = Backoff(base_s=1.0, max_s=8.0)
    assert b.wait_s() == 0.0
    for n, cap in enumerate((1, 2, 4, 8, 8, 8), start=1):
        delay = b.failed()
        assert cap / 2 <= delay <= cap, (n, delay)  # "equal jitter": in [cap/2, cap]
        assert 0 < b.wait_s() <= delay
    assert b.failed(retry_after_s=30.0) == 30.0  # the server's Retry-After wins when longer
    b.succeeded()
    assert b.failed() <= 1.0  # a success starts the doubling again
    b.clear()
    assert b.wait_s() == 0.0


def test_upload_command_without_upload_section_is_one_line(tmp_path):
    rig = tmp_path / "rig.yaml"
    rig.write_text((REPO / "configs" / "sim-single.yaml").read_text())
    r = subprocess.run([sys.executable, "-m", "app.upload", "--config", str(rig), "--once"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "has no upload: section" in r.stderr, r.stderr
