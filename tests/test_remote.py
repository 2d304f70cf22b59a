"""The plant protocol and server (docs/remote.md): the wire format, a parser that survives any bytes, a served
episode equal to the in-process one, and a server that survives bad clients without applying more than the limits."""

from __future__ import annotations

import json
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from conftest import one_line_error, run_cli

from tnctl.sim.design import design_model
from tnctl.sim.episode import run_episode
from tnctl.sim.errors import ConfigError
from tnctl.sim.lqr import LQRConfig, LQRController
from tnctl.sim.model import PlantSpec, build
from tnctl.sim.plant import Plant, PlantConfig
from tnctl.sim.plant_client import RemotePlant
from tnctl.sim.plant_server import PlantServer, ServerConfig, Session
from tnctl.sim.protocol import (
    ABORTED,
    CMD_MAGIC,
    END,
    RUNNING,
    CommandParser,
    ProtocolError,
    cmd_size,
    decode_observation,
    encode_command,
    encode_observation,
    hello_line,
    obs_size,
    parse_hello,
)
from tnctl.sim.remote import mechanism_hello

X0 = np.array([0.1, -0.1, 0.0, 0.0])
ROOT = Path(__file__).resolve().parent.parent


def make_plant(mechanism: str = "double_pendulum", seed: int = 0) -> Plant:
    return Plant(build(PlantSpec(mechanism=mechanism)), PlantConfig(), np.random.default_rng(seed))


@contextmanager
def served(config: ServerConfig | None = None, sessions: int = 1, x0: np.ndarray = X0) -> Iterator[tuple[PlantServer, list[Session]]]:
    """A plant server on a free port in a thread; yields it and the list its sessions end up in."""
    server = PlantServer(make_plant, x0, config=config or ServerConfig())
    done: list[Session] = []
    thread = threading.Thread(target=lambda: done.extend(server.serve(sessions)), daemon=True)
    thread.start()
    try:
        yield server, done
    finally:
        thread.join(timeout=20)
        server.close()
    assert not thread.is_alive(), "the server did not finish its sessions"


class RawClient:
    """A client that speaks the protocol by hand, to send what a correct client never would."""

    def __init__(self, port: int, duration: float = 0.3, hello: dict | None = None) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        self.mech = make_plant().mechanism
        self.sock.sendall(hello_line(hello if hello is not None else {**mechanism_hello(self.mech), "duration": duration}))
        self.buf = b""
        self.reply = self._line()  # keeps what came after the line: the first observation may share its segment

    def _line(self) -> dict:
        data = b""
        while b"\n" not in data:
            chunk = self.sock.recv(4096)
            if not chunk:
                break
            data += chunk
        line, _, rest = data.partition(b"\n")
        self.buf = rest
        return json.loads(line)

    def observe(self) -> tuple[int, int]:
        size = obs_size(self.mech.n, self.mech.m)
        while len(self.buf) < size:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("closed")
            self.buf += chunk
        obs = decode_observation(self.buf[:size], self.mech.n, self.mech.m)
        self.buf = self.buf[size:]
        return obs.step, obs.status

    def run(self, answer) -> tuple[int, dict]:  # answer(k) -> bytes to send for step k; returns the last status, the summary
        while True:
            k, status = self.observe()
            if status != RUNNING:
                while b"\n" not in self.buf:
                    self.buf += self.sock.recv(65536)
                return status, json.loads(self.buf.partition(b"\n")[0])
            self.sock.sendall(answer(k))


# -- the wire format ----------------------------------------------------------------------------------------
def test_frames_round_trip_and_reject_corruption() -> None:
    y, x, u = np.array([0.1, -0.2]), np.array([0.1, -0.2, 3.0, np.nan]), np.array([1.5, -0.5])
    frame = encode_observation(7, END, 0.07, y, x, u)
    assert len(frame) == obs_size(2, 2) == 4 + 4 + 1 + 3 + 8 + 8 * (2 + 4 + 2) + 4 == 88  # docs/remote.md's layout
    assert cmd_size(2) == 4 + 4 + 8 * 2 + 4 == 28
    obs = decode_observation(frame, 2, 2)
    assert (obs.step, obs.status, obs.time) == (7, END, 0.07)
    np.testing.assert_array_equal(obs.y, y)
    np.testing.assert_array_equal(obs.applied, u)
    np.testing.assert_array_equal(np.isnan(obs.x), [False, False, False, True])
    for bad in (frame[:-1], frame[:10] + bytes([frame[10] ^ 1]) + frame[11:], b"XXXX" + frame[4:]):
        with pytest.raises(ProtocolError):
            decode_observation(bad, 2, 2)
    # The documented layout, packed independently: magic, k, status, 3 pad bytes, time, values, crc32.
    body = b"TNc1" + struct.pack("<I", 3) + struct.pack("<2d", 0.25, -1.0)
    assert encode_command(3, np.array([0.25, -1.0])) == body + struct.pack("<I", zlib.crc32(body))


def test_hello_names_the_version_and_protocol() -> None:
    assert parse_hello(hello_line({"a": 1}).rstrip(), "x")["a"] == 1
    with pytest.raises(ProtocolError, match=r"version 99.*version 1"):
        parse_hello(json.dumps({"protocol": "tnctl-plant", "version": 99}).encode(), "the plant")
    with pytest.raises(ProtocolError, match="does not speak"):
        parse_hello(b'{"protocol": "http"}', "the plant")
    with pytest.raises(ProtocolError, match="no JSON"):
        parse_hello(b"\xff\xfe GET /", "the plant")


def test_parser_fuzz_recovers_every_valid_command_from_garbage_at_any_split() -> None:
    rng = np.random.default_rng(1)
    m = 2
    for trial in range(200):
        stream, sent = b"", []
        for k in range(rng.integers(1, 8)):
            junk = rng.bytes(int(rng.integers(0, 40)))
            if rng.random() < 0.3:  # a corrupted command (its checksum fails) or a truncated one
                broken = bytearray(encode_command(100 + k, rng.normal(size=m)))
                if rng.random() < 0.5:
                    broken[int(rng.integers(4, len(broken)))] ^= 0xFF
                else:
                    broken = broken[: int(rng.integers(1, len(broken)))]
                junk += bytes(broken)
            u = rng.normal(size=m) * 10 ** rng.uniform(-3, 6)
            stream += junk + encode_command(k, u)
            sent.append((k, u))
        parser, got, at = CommandParser(m), [], 0
        while at < len(stream):  # arbitrary fragmentation, as TCP may deliver it
            step = int(rng.integers(1, 30))
            got += parser.feed(stream[at : at + step])
            at += step
        assert [k for k, _ in got] == [k for k, _ in sent], trial
        for (_, a), (_, b) in zip(got, sent, strict=True):
            np.testing.assert_array_equal(a, b)
        assert parser.garbage_bytes <= len(stream) - len(sent) * cmd_size(m)


def test_parser_never_raises_on_random_bytes_and_keeps_its_buffer_bounded() -> None:
    rng = np.random.default_rng(2)
    parser = CommandParser(2)
    for _ in range(300):
        data = rng.bytes(int(rng.integers(0, 5000)))
        if rng.random() < 0.2:
            data = CMD_MAGIC + data  # a magic followed by anything
        parser.feed(data)
        assert len(parser._buf) <= 65536
    parser.feed(b"\x00" * 200_000)  # a flood
    assert len(parser._buf) <= 65536


# -- a served episode ---------------------------------------------------------------------------------------
class LQR:
    def __init__(self) -> None:
        self.lqr = LQRController(design_model(build(PlantSpec())), np.zeros(2), LQRConfig(dt=0.01))

    def reset(self) -> None:
        pass

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        return self.lqr(x)


@pytest.mark.slow
@pytest.mark.parametrize("lockstep", [True, False])
def test_a_served_episode_equals_the_in_process_one(lockstep: bool) -> None:
    local = run_episode(make_plant(), LQR(), X0, 0.5)
    config = ServerConfig(lockstep=True, timeout=5.0) if lockstep else ServerConfig()
    for _attempt in range(3):  # paced, a reply that a busy machine delays past the deadline gets the safe action: try again
        with served(config) as (server, sessions):
            remote = RemotePlant(server.url, build(PlantSpec()), duration=0.5)
            ep = run_episode(remote, LQR(), X0, 0.5)
            summary = remote.close()
        assert summary is not None and summary["outcome"] == "end" and summary["steps"] == 50
        assert sessions[0].counts.commands + sessions[0].counts.timeouts == 50
        if sessions[0].counts.timeouts == 0 or lockstep:
            break
    assert bool(sessions[0].realtime) != lockstep  # paced: the pacing report; lockstep: none
    if sessions[0].counts.timeouts:  # paced on a machine too busy for the deadline three times: the lockstep case compares
        return
    # Same seed, same torques: the same trajectory, bit for bit (the plant is the same MuJoCo model either way).
    np.testing.assert_array_equal(ep.true_state, local.true_state)
    np.testing.assert_array_equal(ep.measurement, local.measurement)
    np.testing.assert_array_equal(ep.torque, local.torque)


def test_the_controller_is_told_the_safe_action_the_plant_took_instead_of_its_command() -> None:
    class Slow(LQR):
        def __init__(self) -> None:
            super().__init__()
            self.told: list[np.ndarray] = []
            self.asked: list[np.ndarray] = []

        def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
            if round(t / 0.01) == 3:
                time.sleep(0.03)  # far past the 8 ms deadline: the plant takes the safe action for step 3
            self.asked.append(np.clip(super().__call__(t, y, x), -2, 2))
            return self.asked[-1]

        def actuated(self, u: np.ndarray) -> None:
            self.told.append(u.copy())

    ctrl = Slow()
    with served() as (server, sessions):
        remote = RemotePlant(server.url, build(PlantSpec()), duration=0.1)
        ep = run_episode(remote, ctrl, X0, 0.1)
        remote.close()
    assert sessions[0].counts.timeouts >= 1 and sessions[0].counts.late >= 1
    np.testing.assert_array_equal(ctrl.told[3], 0.0)  # what the plant applied, zero, not the late command
    assert np.abs(ctrl.asked[3]).max() > 0.1
    np.testing.assert_array_equal(np.array(ctrl.told), ep.torque)  # the episode records the same torques
    np.testing.assert_array_equal(ep.torque, sessions[0].arrays["torque"])
    local = Slow()
    run_episode(make_plant(), local, X0, 0.1)
    assert local.told == []  # an in-process plant does not tell (its applied torque would carry the torque noise)


@pytest.mark.slow
def test_a_client_the_server_gives_up_on_is_told_why_in_one_line() -> None:
    class Frozen(LQR):
        stalled = False

        def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
            # Once, from step 2 on (a loaded machine may make the client miss step 2 itself, whose observation it then
            # never sees). 100 periods: the server ends the session at max_missed 5; a shorter stall (it was 0.2 s)
            # let a server thread starved on a loaded machine step fewer than 5 periods before the client answered.
            if round(t / 0.01) >= 2 and not self.stalled:
                self.stalled = True
                time.sleep(1.0)
            return super().__call__(t, y, x)

    with served(ServerConfig(max_missed=5)) as (server, sessions):
        remote = RemotePlant(server.url, build(PlantSpec()), duration=1.0)
        with pytest.raises(ConfigError, match=r"ended the session at step \d+: the client stalled: no valid command for 5 periods"):
            run_episode(remote, Frozen(), X0, 1.0)
        remote.close()
    assert "stalled" in sessions[0].outcome


class Stalls(LQR):
    """The LQR, sleeping before it answers at chosen steps (a client preempted on a loaded machine)."""

    def __init__(self, stalls: dict[int, float]) -> None:
        super().__init__()
        self.stalls, self.answered = stalls, []

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        k = round(t / 0.01)
        self.answered.append(k)
        time.sleep(self.stalls.get(k, 0.0))
        return super().__call__(t, y, x)


@pytest.mark.parametrize(("at", "stale"), [(10, 2), (48, 1)])
def test_a_client_that_fell_behind_answers_the_newest_observation_and_counts_what_it_skipped(at: int, stale: int) -> None:
    """45 ms (4.5 periods) late at step `at`: the observations sent meanwhile are skipped, not answered late one by one
    (at least `stale`); at 48 of 50 the server has ended the session (final observation, summary, close) before the
    late command goes out, and only observation 49 is stale."""
    ctrl = Stalls({at: 0.045})
    with served() as (server, sessions):
        remote = RemotePlant(server.url, build(PlantSpec()), duration=0.5)
        ep = run_episode(remote, ctrl, X0, 0.5)
        summary = remote.close()
    assert summary is not None and summary["outcome"] == "end" and len(ep.torque) == 50  # a normal end, all 50 steps
    # the stall's skips begin right after it; a loaded machine may have made the client miss an earlier one too
    after = [k for k in ep.skipped if k > at]
    assert len(after) >= stale and after[0] == at + 1 and remote.skipped == len(ep.skipped)
    assert sorted(ctrl.answered) == sorted(set(range(50)) - set(ep.skipped))  # each observation answered or skipped, none twice
    assert np.isnan(ep.commanded[ep.skipped]).all()
    c = summary["counts"]
    assert c["commands"] + c["timeouts"] == 50 and c["timeouts"] >= len(ep.skipped)
    np.testing.assert_array_equal(ep.torque, sessions[0].arrays["torque"])  # the episode holds every step the plant ran


def test_a_command_sent_after_the_servers_final_observation_is_no_failure() -> None:
    """The server ended the session (final observation, summary) and reset the connection before the client's last
    command went out: the send fails, and the session still ends normally, with the summary."""
    mech = make_plant().mechanism
    listener = socket.create_server(("127.0.0.1", 0))
    summary = {"client": "x", "outcome": "end", "steps": 1, "counts": {}, "reply_ms": {}, "realtime": {}}

    def serve() -> None:
        conn, _ = listener.accept()
        conn.recv(65536)  # the hello
        accept = {"ok": True, **mechanism_hello(mech), "period": 0.01, "steps": 1, "true_state": True}
        zero, x = np.zeros(mech.m), np.zeros(2 * mech.n)
        conn.sendall(hello_line(accept) + encode_observation(0, RUNNING, 0.0, x[: mech.n], x, zero))
        conn.sendall(encode_observation(1, END, 0.01, x[: mech.n], x, zero) + (json.dumps(summary) + "\n").encode())
        conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        conn.close()  # a reset, not a FIN: the client's next send fails

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        remote = RemotePlant(f"tcp://127.0.0.1:{listener.getsockname()[1]}", build(PlantSpec()), duration=0.01)
        remote.reset(X0)
        thread.join(timeout=10)
        time.sleep(0.2)  # the reset has arrived
        np.testing.assert_array_equal(remote.step(np.ones(mech.m)), 0.0)  # the torque the final observation says was applied
        assert remote.status == "ok" and remote.close() == summary
    finally:
        listener.close()


def test_the_handshake_refuses_another_mechanism_version_or_duration() -> None:
    with served(sessions=1) as (server, sessions):
        with pytest.raises(ConfigError, match=r"refused.*another mechanism.*acrobot"):
            RemotePlant(server.url, build(PlantSpec(mechanism="acrobot")), duration=0.5)
        bad = RawClient(server.port, hello={"protocol": "tnctl-plant", "version": 2})
        assert not bad.reply["ok"] and "version 2" in bad.reply["error"]
        assert not RawClient(server.port, duration=1e6).reply["ok"]
        RawClient(server.port, duration=0.05).run(lambda k: encode_command(k, np.zeros(2)))  # refusals took no session
    assert [s.outcome.split(":")[0] for s in sessions] == ["refused", "refused", "refused", "end"]


@pytest.mark.slow
def test_bad_commands_get_the_safe_action_and_never_more_than_the_limits() -> None:
    """Random bytes, truncated frames, NaN and huge torques, a second command for a step and one for the future:
    each is counted, and every torque the plant applied lies within the actuator limits."""
    rng = np.random.default_rng(3)
    lo, hi = make_plant().mechanism.torque_min, make_plant().mechanism.torque_max

    def answer(k: int) -> bytes:
        kind = k % 6
        if kind == 0:
            return rng.bytes(37)  # garbage only: a timeout
        if kind == 1:
            return encode_command(k, np.array([np.nan, 1.0]))
        if kind == 2:
            return encode_command(k, np.array([1e300, -1e300]))
        if kind == 3:
            return encode_command(k, np.array([0.5, 0.5]))[:-3]  # truncated: a timeout
        if kind == 4:
            return encode_command(k, np.array([0.1, 0.1])) * 2 + encode_command(k + 5, np.zeros(2))
        return rng.bytes(11) + encode_command(k, np.array([-0.2, 0.3]))

    # max_missed above the 60 steps: a loaded machine (CI) delayed 10 replies in a row past the 9 ms deadline, and the
    # server ended the session as stalled; what this test counts is each reply's fate, the stall rule has its own test
    with served(ServerConfig(timeout=0.009, max_missed=61)) as (server, sessions):
        RawClient(server.port, duration=0.6).run(answer)
    s = sessions[0]
    assert s.outcome == "end" and s.steps == 60
    c = s.counts
    assert c.commands + c.invalid + c.timeouts == 60  # each step had exactly one fate
    # What arrived in time had these fates; a reply that a busy machine delayed past the deadline is a timeout instead
    # (and counted late when it comes: any kind of reply may be the late one).
    assert c.invalid <= 10 and c.clipped <= 10 and c.invalid + c.clipped + c.late >= 20
    assert c.timeouts >= 20 and c.commands + c.late >= 29
    assert c.invalid + c.clipped + c.timeouts + c.late >= 38 and c.garbage_bytes > 0 and c.bad_frames >= 10 - c.late
    applied = s.arrays["torque"]
    assert np.all(applied >= lo) and np.all(applied <= hi)
    zero = np.zeros(2)
    for k, u in enumerate(applied):
        expected = {2: hi * [1, 0] + lo * [0, 1], 4: np.array([0.1, 0.1]), 5: np.array([-0.2, 0.3])}.get(k % 6, zero)
        assert np.array_equal(u, expected) or np.array_equal(u, zero), (k, u)  # the command's torque (clipped), or the safe action


def test_hold_repeats_the_last_applied_torque() -> None:
    def answer(k: int) -> bytes:
        return encode_command(k, np.array([0.3, -0.4])) if k < 3 else encode_command(k, np.array([np.inf, 0.0]))

    # lockstep: no reply can be late, so every safe action here is the invalid torque's
    with served(ServerConfig(on_timeout="hold", lockstep=True, timeout=5.0)) as (server, sessions):
        RawClient(server.port, duration=0.1).run(answer)
    np.testing.assert_array_equal(sessions[0].arrays["torque"], np.tile([0.3, -0.4], (10, 1)))


def test_a_stalled_or_vanished_client_ends_its_session_and_the_server_serves_the_next() -> None:
    with served(ServerConfig(timeout=0.002, max_missed=5), sessions=3) as (server, sessions):
        stalled = RawClient(server.port, duration=1.0)
        status, summary = stalled.run(lambda k: b"")  # answers nothing: told why at the end
        assert status == ABORTED and "stalled" in summary["outcome"]
        gone = RawClient(server.port, duration=1.0)
        gone.observe()
        gone.sock.sendall(encode_command(0, np.zeros(2)) + encode_command(1, np.zeros(2))[:5])
        gone.sock.close()  # mid-frame, mid-run
        RawClient(server.port, duration=0.05).run(lambda k: encode_command(k, np.zeros(2)))
    assert "stalled" in sessions[0].outcome and sessions[0].counts.timeouts == 5
    assert "went away" in sessions[1].outcome
    assert sessions[2].outcome == "end"


# -- the commands -------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--plant", "tcp://127.0.0.1:1"], "cannot reach the plant at tcp://127.0.0.1:1"),
        (["--plant", "udp://x:5"], "expected tcp://HOST:PORT"),
        (["--plant", "tcp://127.0.0.1:5", "--switch-at", "0.05", "--switch-params", "changed"], "--switch-at is the served plant's"),
        (["--plant", "tcp://127.0.0.1:5", "--meas-noise", "0.01"], "--meas-noise is the served plant's"),
        (["--plant", "tcp://127.0.0.1:5", "--realtime"], "keeps its own clock"),
        (["--plant", "tcp://127.0.0.1:5", "--seed", "3"], "--seed is the served plant's"),
    ],
)
@pytest.mark.slow
def test_control_plant_bad_input_is_one_line(args: list[str], message: str, tmp_path, capsys, monkeypatch) -> None:
    from tnctl.sim import plant_client

    monkeypatch.setattr(plant_client, "CONNECT_PATIENCE", 0.3)  # a refused port is retried this long (5 s by default)
    out = tmp_path / "r.json"
    code, _, err = run_cli(["control", "--controller", "lqr", "--duration", "0.1", "--json", str(out), *args], capsys)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--on-timeout", "brake"], "--on-timeout"),
        (["--timeout-ms", "12"], "--timeout-ms must be in (0, 10) ms"),
        (["--timeout-ms", "-1", "--lockstep"], "--timeout-ms must be > 0 ms"),
        (["--sessions", "-1"], "--sessions"),
        (["--port", "70000"], "--port"),
        (["--mechanism", "nope"], "nope"),
        (["--switch-at", "1"], "--switch-params"),
        (["--init", "shoulder=9,bogus=1"], "bogus"),
    ],
)
def test_plant_serve_bad_input_is_one_line(args: list[str], message: str, capsys) -> None:
    code, _, err = run_cli(["plant", "serve", "--port", "0", *args], capsys)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err


def test_plant_serve_refuses_an_address_in_use(capsys) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        code, _, err = run_cli(["plant", "serve", "--port", str(s.getsockname()[1])], capsys)
    assert code == 2 and "cannot listen on 127.0.0.1" in err and len(err.strip().splitlines()) == 1, err


@contextmanager
def plant_serve(*args: str) -> Iterator[str]:
    """A `tnctl plant serve` process for one session; yields its URL."""
    server = subprocess.Popen([sys.executable, "-m", "tnctl", "plant", "serve", "--port", "0", *args], stdout=subprocess.PIPE, text=True)
    try:
        assert server.stdout is not None
        yield server.stdout.readline().split(" on ")[1].split(",")[0]
        server.wait(timeout=20)
    finally:
        server.kill()


@pytest.mark.slow
def test_control_under_stalls_ends_normally_with_its_counts(tmp_path, capsys, monkeypatch) -> None:
    """`tnctl control --plant` whose controller sleeps 45-90 ms (4.5-9 periods) at three steps: the episode ends
    normally, with the success rule's exit code, and the JSON counts the server's timeouts and late commands and the
    observations the client skipped. The LQR: a client whose every step is fast catches up at once, however loaded
    the machine (tools/bench_remote_stalls.py measures the adaptive MPC's)."""
    sys.path.insert(0, str(ROOT / "tools"))
    from bench_remote_stalls import StallingController

    from tnctl.experiments import closed_loop

    build = closed_loop.build_controller
    stalls = {50: 0.045, 120: 0.06, 200: 0.09}

    def stalling(*args, **kwargs):
        ctrl, target = build(*args, **kwargs)
        return StallingController(ctrl, stalls), target

    monkeypatch.setattr(closed_loop, "build_controller", stalling)
    out = tmp_path / "r.json"
    with plant_serve("--params", "changed") as url:
        code, said, err = run_cli(["control", "--plant", url, "--controller", "lqr", "--duration", "3", "--json", out], capsys)
    assert code in (0, 1), err  # the episode ended normally: no one-line error (exit 2)
    met = json.loads(out.read_text())
    assert code == (0 if met["success"] else 1)
    server, skipped = met["remote"]["server"], met["remote"]["skipped"]
    assert server["outcome"] == "end" and server["steps"] == met["steps"] == 300
    c = server["counts"]
    assert skipped >= 3 and c["timeouts"] >= skipped and c["late"] >= 3  # each stall: its command late, >= 1 stale observation
    assert c["commands"] + c["timeouts"] == 300
    assert f"; {skipped} stale observations skipped" in said


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "code", "said"), [(signal.SIGINT, 130, "tnctl: interrupted"), (signal.SIGTERM, 143, "tnctl: terminated")])
def test_a_stopped_server_reports_the_session_in_progress(tmp_path, sig: int, code: int, said: str) -> None:
    """Ctrl-C (or SIGTERM) on `plant serve` mid-session: the client is told (an aborted observation, the summary), the
    server prints the session's line, writes its --json and --out (the episode up to there), then stops (130, 143)."""
    js, out = tmp_path / "s.json", tmp_path / "s.npz"
    args = [sys.executable, "-m", "tnctl", "plant", "serve", "--port", "0", "--json", str(js), "--out", str(out)]
    # the default SIGINT, as a terminal's Ctrl-C finds it (a background job of a non-interactive shell ignores it)
    default = lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)  # noqa: E731
    server = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=default)
    try:
        assert server.stdout is not None
        port = int(server.stdout.readline().split(" on tcp://127.0.0.1:")[1].split(",")[0])

        def answer(k: int) -> bytes:
            if k == 30:
                server.send_signal(sig)
            return encode_command(k, np.zeros(2))

        status, summary = RawClient(port, duration=5.0).run(answer)
        stdout, stderr = server.communicate(timeout=20)
    finally:
        server.kill()
    assert status == ABORTED and summary["outcome"] == "interrupted: the server was stopped" and 30 <= summary["steps"] < 500
    assert server.returncode == code and stderr.strip() == said, stderr
    assert stdout.strip().splitlines()[-1].startswith("session 1 (127.0.0.1:") and "interrupted: the server was stopped" in stdout
    assert json.loads(js.read_text())["sessions"] == [summary]
    with np.load(out) as arrays:
        assert len(arrays["time"]) == summary["steps"] + 1 and len(arrays["torque"]) == len(arrays["commanded"]) == summary["steps"]


@pytest.mark.slow
def test_a_served_session_never_loads_torch() -> None:
    """`plant serve` is MuJoCo alone: a whole served session (lockstep) runs without importing torch, so the server
    starts in well under a second (the controllers' import of torch took 1.5 s of its 2.2 s)."""
    code = (
        "import sys; from tnctl.cli import main; c = main(['plant', 'serve', '--port', '0', '--lockstep']);"
        "print('torch loaded:', 'torch' in sys.modules); sys.exit(c)"
    )
    server = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert server.stdout is not None
        port = int(server.stdout.readline().split(" on tcp://127.0.0.1:")[1].split(",")[0])
        _, summary = RawClient(port, duration=0.2).run(lambda k: encode_command(k, np.zeros(2)))
        stdout, stderr = server.communicate(timeout=20)
    finally:
        server.kill()
    assert server.returncode == 0 and summary["outcome"] == "end" and summary["steps"] == 20, (stderr, summary)
    assert stdout.strip().splitlines()[-1] == "torch loaded: False", stdout


@pytest.mark.slow
def test_a_plant_without_a_true_state_is_judged_on_the_estimate(tmp_path, capsys) -> None:
    """`plant serve --no-true-state` (NaN for the true state, as hardware without a state sensor): `control --plant`
    scores the run on its estimate, says so in its JSON and its line; a controller that reads the true state is refused."""
    js, npz = tmp_path / "r.json", tmp_path / "r.npz"
    with plant_serve("--no-true-state", "--lockstep", "--sessions", "2") as url:  # lockstep: no timeout a busy machine could cause
        code, _, err = run_cli(["control", "--plant", url, "--controller", "lqr", "--duration", "1.5", "--json", js], capsys)
        one_line_error(code, err, "reports no true state", "--controller lqr")
        code, said, err = run_cli(["control", "--plant", url, "--duration", "1.5", "--json", js, "--out", npz], capsys)
    met = json.loads(js.read_text())
    assert code == (0 if met["success"] else 1), err
    assert met["scored_on"] == "estimate" and met["estimate_bias"] is None and met["remote"]["server"]["outcome"] == "end"
    assert said.startswith(("success (mpc + ukf, judged on its estimate", "FAILED (mpc + ukf, judged on its estimate"))
    with np.load(npz) as arrays:
        assert np.isnan(arrays["true_state"]).all()  # nothing of the truth reached the client
        final = arrays["estimate"][-1]  # the estimate after the last step answered, held to the end
    np.testing.assert_allclose(list(met["final_error"].values()), final[:2], rtol=0, atol=1e-12)


def test_the_estimate_a_run_is_judged_on_holds_over_the_steps_not_answered() -> None:
    from tnctl.control.controllers import ControlTrace
    from tnctl.experiments.closed_loop import estimated_states
    from tnctl.sim.episode import Episode

    trace = ControlTrace()
    for k in (0, 1, 4):  # steps 2, 3 skipped; 5 is the final observation
        trace.add(k * 0.01, np.full(4, float(k)), None, (0.0,) * 7)
    ep = Episode(np.arange(6) * 0.01, np.full((6, 4), np.nan), np.zeros((6, 2)), np.zeros((5, 2)), np.zeros((5, 2)), skipped=[2, 3])
    np.testing.assert_array_equal(estimated_states(ep, trace, 2)[:, 0], [0, 1, 1, 1, 4, 4])


@pytest.mark.slow
def test_control_over_the_socket_matches_in_process(tmp_path, capsys) -> None:
    """`tnctl plant serve --lockstep` + `tnctl control --plant`: the TN-MPC with the UKF over the socket runs the in-process
    episode (lockstep: no deadline a busy machine could miss; tools/bench_plant_socket.py measures the paced runs). The
    server is a process of its own; the two `control` runs are this one's."""
    with plant_serve("--lockstep", "--json", str(tmp_path / "server.json")) as url:
        code, _, err = run_cli(["control", "--plant", url, "--duration", "2", "--json", tmp_path / "remote.json"], capsys)
        assert code == 0, err
    code, _, err = run_cli(["control", "--duration", "2", "--json", tmp_path / "local.json"], capsys)
    assert code == 0, err
    remote, here = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("remote", "local"))
    served_summary = json.loads((tmp_path / "server.json").read_text())["sessions"][0]
    assert remote["remote"]["server"] == served_summary and served_summary["outcome"] == "end"
    assert remote["success"] and here["success"] and served_summary["counts"]["timeouts"] == 0 and remote["remote"]["skipped"] == 0
    assert remote["final_error"] == here["final_error"] and remote["cost"] == here["cost"]
