"""Live viewing (docs/recordings.md, "Live viewing"): a run streamed into a real rerun gRPC server while it goes on,
the viewer ending with the file's rows, the file as without live viewing, the missing viewer and the flags."""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
import warnings
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import rerun_cli
from conftest import run_cli
from rerun.chunk import RrdReader
from rrd_helpers import recording_name, recording_properties, rrd_rows, rrd_scalars, rrd_text_log, rrd_views

from tnctl.cli.app import build_parser, main
from tnctl.cli.live import live_config, open_live
from tnctl.cli.options import RERUN_SCRIPT_FLAGS, flag_message
from tnctl.sim.errors import ConfigError
from tnctl.viz.live_config import LiveConfig, viewer_address
from tnctl.viz.recording import Recording

ROOT = Path(__file__).resolve().parent.parent
#: The rerun binary itself (not the `rerun` script, a Python wrapper whose kill would leave the server running).
RERUN = Path(rerun_cli.__file__).parent / "rerun"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def _received(path: Path) -> dict[str, int]:
    """Non-static rows per entity in what the server has written so far: a file still being written has no footer
    and may end in a message half-written at this instant (the chunks before it count)."""
    rows: dict[str, int] = {}
    if not path.exists():
        return rows
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no footer": it is still being written
        try:
            for chunk in RrdReader(str(path)).stream().to_chunks():
                if not chunk.is_static:
                    rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        except Exception:  # the half-written end: what came before it stands
            pass
    return rows


@pytest.fixture
def server(tmp_path: Path):
    """A real rerun gRPC server on loopback (the `rerun` CLI with `--save`: what it receives lands in a file)."""
    if not RERUN.exists():
        pytest.skip("no rerun CLI beside the interpreter")
    port = _free_port()
    saved = tmp_path / "received.rrd"
    proc = subprocess.Popen(
        [str(RERUN), "--bind", "127.0.0.1", "--port", str(port), "--save", str(saved)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 20
        while not _listening(port):
            assert proc.poll() is None and time.monotonic() < deadline, "the rerun server did not start"
            time.sleep(0.05)
        yield port, saved, proc
    finally:
        proc.kill()
        proc.wait(timeout=10)


def _tnctl(*args: str) -> list[str]:
    return [sys.executable, "-m", "tnctl", *args]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl"}


CONTROL = ("control", "--duration", "3")


@pytest.mark.slow
def test_control_streams_while_running_and_file_is_unchanged(server, tmp_path: Path, capsys) -> None:
    port, received, _ = server
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    live_rrd, ref_rrd = tmp_path / "live.rrd", tmp_path / "ref.rrd"
    run = subprocess.Popen(
        _tnctl(*CONTROL, "--connect", "--url", url, "--rrd", str(live_rrd)), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    mid: dict[str, int] = {}
    try:
        deadline = time.monotonic() + 120
        while run.poll() is None and time.monotonic() < deadline:
            rows = _received(received)
            if rows.get("/state/shoulder", 0) > 0 and rows.get("/estimate/shoulder", 0) > 0 and run.poll() is None:
                mid = rows  # read while the run was still going (checked again just after the read)
                break
            time.sleep(0.05)
        _, err = run.communicate(timeout=120)
    finally:
        run.kill()
    assert run.returncode == 0, err.decode()
    # The same run without live viewing (in this process: the live one is the subprocess): what the file held before.
    code, _, ref_err = run_cli([*CONTROL, "--rrd", ref_rrd], capsys)
    assert code == 0, ref_err
    assert mid, "nothing arrived while the run was going"
    steps = 300
    for entity in ("/state/shoulder", "/measurement/elbow", "/torque/elbow", "/world/mechanism", "/estimate/shoulder", "/timing/step_ms"):
        assert 0 < mid.get(entity, 0) < steps, (entity, mid.get(entity))
    assert "/events" not in mid  # sent once the outcome is known
    print(f"mid-run rows: state {mid['/state/shoulder']}, estimate {mid['/estimate/shoulder']} of {steps + 1}")
    # The viewer ends with the file's rows, each once.
    file_rows = rrd_rows(live_rrd)
    assert file_rows["/state/shoulder"] == steps + 1 and file_rows["/torque/elbow"] == steps
    deadline = time.monotonic() + 20
    while _received(received) != file_rows and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _received(received) == file_rows
    # The saved file holds what it holds without live viewing.
    assert rrd_rows(ref_rrd) == file_rows
    assert (recording_name(live_rrd), recording_name(ref_rrd)) == ("live", "ref")  # each file's stem, as before
    assert recording_properties(live_rrd) == recording_properties(ref_rrd)
    assert rrd_views(live_rrd) == rrd_views(ref_rrd)
    assert rrd_text_log(live_rrd) == rrd_text_log(ref_rrd)
    for entity in ("/state/shoulder", "/measurement/elbow", "/torque/shoulder", "/estimate/elbow.vel", "/prediction/elbow"):
        assert rrd_scalars(live_rrd, entity) == rrd_scalars(ref_rrd, entity), entity


@pytest.mark.slow
def test_viewer_gone_mid_run_neither_hangs_nor_fails(server, tmp_path: Path) -> None:
    port, received, proc = server
    rrd = tmp_path / "sim.rrd"
    run = subprocess.Popen(
        _tnctl("simulate", "--duration", "10", "--connect", "--url", f"rerun+http://127.0.0.1:{port}/proxy", "--rrd", str(rrd)),
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 60
        while not _received(received).get("/state/shoulder") and run.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        proc.kill()  # the viewer goes away while the run goes on
        _, err = run.communicate(timeout=60)
    finally:
        run.kill()
    assert run.returncode == 0, err.decode()
    assert rrd_rows(rrd)["/state/shoulder"] == 1001
    assert "Traceback" not in err.decode()


def test_missing_viewer_continue_and_stop(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    url = f"rerun+http://127.0.0.1:{_free_port()}/proxy"  # nothing listens there
    go, stop = tmp_path / "go.rrd", tmp_path / "stop.rrd"
    assert main(["simulate", "--duration", "0.1", "--connect", "--url", url, "--rrd", str(go)]) == 0
    said = [line for line in capsys.readouterr().err.splitlines() if "viewer" in line]
    assert len(said) == 1 and said[0].startswith(f"tnctl: no rerun viewer at {url}") and "goes on" in said[0]
    assert rrd_rows(go)["/state/shoulder"] == 11
    stopped = ["--on-no-viewer", "stop", "--rrd", str(stop), "--json", str(tmp_path / "s.json")]
    assert main(["simulate", "--duration", "0.1", "--url", url, *stopped]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("tnctl: error: no rerun viewer at") and "nothing written" in err[0]
    assert list(tmp_path.iterdir()) == [go]


def _args(*argv: str) -> argparse.Namespace:
    return build_parser("control").parse_args(["control", *argv])


def test_flags_are_reruns_own_and_parse() -> None:
    theirs = argparse.ArgumentParser()
    rr.script_add_args(theirs)
    sub = next(a for a in build_parser("control")._actions if isinstance(a, argparse._SubParsersAction))
    ours = {s for a in sub.choices["control"]._actions for s in a.option_strings}
    assert {s for a in theirs._actions for s in a.option_strings} - {"-h", "--help"} <= ours
    # written out (parsing imports no rerun), and what rerun's own would parse: dest, kind, default, type
    shape = lambda a: (a.option_strings, a.dest, type(a).__name__, a.default, a.type, a.nargs)  # noqa: E731
    mine = {a.dest: shape(a) for a in sub.choices["control"]._actions}
    assert [shape(a) for a in theirs._actions[1:]] == [mine[flag.removeprefix("--")] for flag in RERUN_SCRIPT_FLAGS]
    code = "import sys; from tnctl.cli.app import build_parser; build_parser('control'); print('rerun' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"
    assert {"--spawn", "--on-no-viewer", "--live-every", "--rrd"} <= ours
    assert live_config(_args()) is None and live_config(_args("--headless")) is None  # headless is the default
    assert live_config(_args("--connect")) == LiveConfig("connect", None, 10)
    assert live_config(_args("--url", "rerun+http://127.0.0.1:9/proxy", "--live-every", "5")) == LiveConfig(
        "connect", "rerun+http://127.0.0.1:9/proxy", 5
    )
    assert live_config(_args("--serve")) == LiveConfig("serve") and live_config(_args("--spawn")) == LiveConfig("spawn")
    for bad, says in (
        (("--stdout",), "--stdout"),
        (("--spawn", "--headless"), "--headless"),
        (("--connect", "--serve"), "--connect and --serve"),
        (("--serve", "--url", "rerun+http://127.0.0.1:9/proxy"), "--url names a viewer to connect to; --serve starts its own"),
        (("--url", "http://127.0.0.1:9/proxy"), "--url 'http://127.0.0.1:9/proxy': expected rerun+http://"),
        (("--url", "rerun+http://127.0.0.1:9/other"), "/proxy"),
        (("--connect", "--live-every", "0"), "--live-every must be"),
        (("--live-every", "-3"), "--live-every must be"),  # checked without a live view too
        (("--on-no-viewer", "maybe"), "valid: continue, stop"),
    ):
        args = _args(*bad)
        with pytest.raises(ConfigError) as err:
            live_config(args)
        assert says in flag_message(str(err.value), args.field_flags), err.value  # as the command prints it
    assert viewer_address("rerun+http://localhost:1234/proxy") == ("localhost", 1234)
    assert viewer_address("rerun://example.org/proxy") == ("example.org", 443)


def test_save_is_rrd(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "s.rrd"
    assert main(["simulate", "--duration", "0.05", "--save", str(out)]) == 0
    assert rrd_rows(out)["/state/shoulder"] == 6
    assert main(["simulate", "--duration", "0.05", "--save", str(out), "--rrd", str(tmp_path / "other.rrd")]) == 2
    assert "both name the recording" in capsys.readouterr().err


class _MemoryLive:
    """A live sink that is a real rerun stream kept in memory, to read back what a viewer would have received."""

    def __init__(self, sent: dict[str, int]) -> None:
        self.recording_id = "0b0e5c55-0000-4000-8000-000000000001"
        self.stream = rr.RecordingStream("tnctl", recording_id=self.recording_id)
        self.memory = self.stream.memory_recording()
        self.sent = sent
        self.failed: str | None = None

    def fail(self, err: BaseException) -> None:
        self.failed = str(err)


def test_final_pass_sends_a_live_stream_only_the_rows_it_lacks(tmp_path: Path) -> None:
    live = _MemoryLive({"/a": 3})
    t = np.arange(10) * 0.01
    with Recording(tmp_path / "r.rrd", live=live) as rec:
        rec.scalars("/a", t, t * 2)
        rec.scalars("/b", t[:4], t[:4])
    viewer = tmp_path / "viewer.rrd"
    viewer.write_bytes(live.memory.drain_as_bytes())
    assert rrd_rows(tmp_path / "r.rrd") == {"/a": 10, "/b": 4}
    assert rrd_rows(viewer) == {"/a": 7, "/b": 4}
    assert rrd_scalars(viewer, "/a")[1] == list(t[3:] * 2)
    assert live.sent == {"/a": 10, "/b": 4}


def _received_whole(path: Path, want: dict[str, int], timeout: float = 20.0) -> dict[str, int]:
    deadline = time.monotonic() + timeout
    while (got := _received(path)) != want and time.monotonic() < deadline:
        time.sleep(0.1)
    return got


@pytest.mark.parametrize("argv", [("simulate", "--duration", "1"), ("estimate", "--duration", "1", "--estimators", "ukf")])
def test_simulate_and_estimate_stream_the_files_rows(server, tmp_path: Path, argv: tuple[str, ...]) -> None:
    port, received, _ = server
    rrd = tmp_path / "run.rrd"
    assert main([*argv, "--connect", "--url", f"rerun+http://127.0.0.1:{port}/proxy", "--rrd", str(rrd)]) == 0
    rows = rrd_rows(rrd)
    assert rows["/state/shoulder"] == 101
    assert _received_whole(received, rows) == rows


def test_pacer_says_when_the_next_step_is_due() -> None:
    from tnctl.sim.pacing import Pacer

    pacer = Pacer(0.01)
    assert pacer.due(1) is None  # no clock before the first step
    pacer.wait(0)
    pacer.done(0)
    first = pacer.due(0)
    assert first is not None and first <= pacer.starts[0]
    assert pacer.due(3) == pytest.approx(first + 0.03, abs=1e-12)


def test_serve_names_the_web_viewer_page_that_shows_the_run(capsys: pytest.CaptureFixture[str]) -> None:
    """`--serve` with rerun's default web port (9090) taken: the line names the port the web viewer really has, and a
    page that connects to the run's gRPC server (`?url=`), not rerun's default it may not have."""
    with socket.socket() as taken:
        taken.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        with contextlib.suppress(OSError):  # already taken by something else: the same case
            taken.bind(("", 9090))
            taken.listen(1)
        live = open_live(_args("--serve"), "control")
        assert live is not None
        try:
            line = capsys.readouterr().err.strip()
            page = re.search(r"in a browser: (http://127\.0\.0\.1:(\d+)/\?url=(\S+))\)$", line)
            assert page is not None, line
            assert line.startswith(f"tnctl: serving the run live at {live.where} ") and live.web == page[1]
            assert int(page[2]) != 9090 and urllib.parse.unquote(page[3]) == live.where
            with urllib.request.urlopen(page[1], timeout=10) as reply:  # the web viewer itself answers there
                assert reply.status == 200 and b"<html" in reply.read()
        finally:
            live.close()


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_serve_stopped_after_the_run_keeps_its_report(tmp_path: Path, sig: int) -> None:
    """`control --serve` with stdout in a file, stopped while it serves after the run (SIGTERM, as a service manager
    stops it, or Ctrl-C): the report line is in the file and the exit code is the run's."""
    out = tmp_path / "stdout.txt"
    default = lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)  # noqa: E731  (a terminal's Ctrl-C finds the default)
    with out.open("w") as stdout:
        run = subprocess.Popen(_tnctl("control", "--controller", "lqr", "--duration", "1.5", "--serve"), env=_env(), stdout=stdout,
                               stderr=subprocess.PIPE, text=True, preexec_fn=default)  # fmt: skip
        try:
            assert run.stderr is not None
            said = []
            for line in iter(run.stderr.readline, ""):
                if "still serving" in line:  # the run is over and written; it serves until stopped
                    said.append(line)
                    break
            run.send_signal(sig)
            _, err = run.communicate(timeout=30)
        finally:
            run.kill()
    assert said and run.returncode == 0, err
    assert out.read_text().startswith("success (lqr): settled")


def test_a_viewer_that_cannot_be_spawned_is_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("PATH", str(tmp_path))  # no `rerun` to spawn (and so no window is opened by this test)
    rrd = tmp_path / "s.rrd"
    assert main(["simulate", "--duration", "0.05", "--spawn", "--rrd", str(rrd)]) == 0
    said = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(said) == 1 and said[0].startswith("tnctl: cannot start the live view (--spawn): ") and "goes on" in said[0]
    assert rrd_rows(rrd)["/state/shoulder"] == 6
