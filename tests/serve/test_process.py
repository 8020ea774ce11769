"""``vjepa-wam serve`` in a subprocess (``vjepa_wam.serve.process``): its port once it listens, one error with its log
when it cannot start, and a stopped server when the block is left, also on an error."""

from __future__ import annotations

import pytest

from vjepa_wam.serve.client import PolicyClient
from vjepa_wam.serve.process import serve_subprocess

pytestmark = pytest.mark.integration


def test_a_server_that_cannot_start_is_one_error_quoting_its_log(tmp_path):
    missing = tmp_path / "missing.ckpt"
    with pytest.raises(RuntimeError, match=r"exited with status 1(.|\n)*missing\.ckpt"):
        with serve_subprocess(["--ckpt_path", str(missing)], tmp_path / "server.log", timeout_s=900):
            pytest.fail("the block ran without a server")


def test_the_server_answers_on_its_port_and_is_stopped_when_the_block_fails(tmp_path, tiny_layout_checkpoint):
    log = tmp_path / "server.log"
    with pytest.raises(KeyError, match="inside"):
        with serve_subprocess(["--ckpt_path", str(tiny_layout_checkpoint)], log, timeout_s=900) as server:
            with PolicyClient(f"ws://127.0.0.1:{server.port}", timeout_s=30) as client:
                assert client.get_server_metadata()["chunk"] == 16
            raise KeyError("inside")
    with pytest.raises(ConnectionError):
        PolicyClient(f"ws://127.0.0.1:{server.port}", timeout_s=5)
    assert "Traceback" not in log.read_text()  # SIGINT: the server's clean exit
