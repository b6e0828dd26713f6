"""``recat-rl serve`` with real server processes on 127.0.0.1 and real clients: session
isolation under batching, resets, malformed messages, limits (full server, idle expiry,
disconnects), token refusal, timeouts, and a PyBullet TorchRL rollout driven through the server
that gives the in-process policy's actions."""

from __future__ import annotations

import re
import socket
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
import torch
from websockets.sync.client import connect

from recat_rl import keys
from recat_rl.cli import main
from recat_rl.envs import make_env
from recat_rl.modules.configuration import MemoryConfig, PolicyConfig
from recat_rl.serving import (
    PolicyClient,
    ServerRefusedError,
    ServingError,
    ServingTimeoutError,
    SessionLostError,
    observation_from_tensordict,
    protocol,
)
from recat_rl.serving.remote_policy import RemotePolicy
from recat_rl.serving.session import SessionStore
from recat_rl.serving.stepper import SessionStepper
from recat_rl.training.checkpoint import save_checkpoint
from recat_rl.training.imitation import load_policy

TOKEN = "s3cret"
SIZE = 32  # the tiny preset's cameras
INSTRUCTIONS = ("transfer two scoops", "transfer three scoops", "put the cube in the bowl")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A tiny ReCAT policy (random weights, fitted normalization) saved as a run folder."""
    run = tmp_path_factory.mktemp("run")
    config = PolicyConfig(preset="tiny")
    torch.manual_seed(0)
    policy = config.build()
    policy.set_normalization({"mean": torch.zeros(8), "std": torch.full((8,), 0.1)})
    save_checkpoint(
        run,
        0,
        model_state=policy.state_dict(),
        model_config=config.to_dict(),
        train_config={},
        trainer_state={"step": 0},
    )
    return run


def _start(checkpoint, *options) -> subprocess.Popen:
    args = [sys.executable, "-m", "recat_rl.cli", "serve", "--checkpoint", str(checkpoint)]
    return subprocess.Popen(
        # one torch thread: two collapse on a loaded 2-core machine (10x slower steps, measured)
        [*args, "--port", "0", "--threads", "1", *options],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
    )


def _url(process: subprocess.Popen) -> str:
    line = process.stdout.readline().decode()  # blocks until listening (or exit)
    found = re.search(r"listening on (ws://\S+)", line)
    assert found, f"server did not start (exit {process.poll()}): {line!r}"
    return found.group(1)


@pytest.fixture(scope="module")
def servers(checkpoint):
    """Two server processes started together: ``open`` (no token, 4 sessions, a long batching
    window so that concurrent steps surely meet) and ``guarded`` (token, 1 s idle expiry)."""
    procs = {
        "open": _start(checkpoint, "--max-sessions", "4", "--max-wait-ms", "50"),
        "guarded": _start(checkpoint, "--token", TOKEN, "--idle-timeout-s", "1"),
    }
    try:
        yield {name: _url(p) for name, p in procs.items()}
    finally:
        for p in procs.values():
            p.terminate()
            p.wait(timeout=30)


def observations(seed: int, steps: int) -> list[dict]:
    """A stream of random observations (different per seed)."""
    rng = np.random.default_rng(seed)
    return [
        {
            "image": {
                c: rng.integers(0, 256, (3, SIZE, SIZE), dtype=np.uint8) for c in ("side", "wrist")
            },
            "state": rng.standard_normal(8).astype(np.float32),
        }
        for _ in range(steps)
    ]


def episode(client: PolicyClient, instruction: str, stream: list[dict], seed: int, barrier=None):
    """Actions [T, 8] and batch sizes of one episode; the barrier makes clients step together."""
    client.reset(instruction, seed=seed)
    actions, batches = [], []
    for obs in stream:
        if barrier is not None:
            barrier.wait(timeout=60)
        reply = client.step(obs)
        actions.append(reply.action)
        batches.append(reply.batch)
    return np.stack(actions), batches


def test_sessions_are_isolated_batched_or_alone(servers):
    url, n, T = servers["open"], 3, 9
    streams = [observations(i, T) for i in range(n)]
    barrier, results = threading.Barrier(n), [None] * n

    def run(i):
        with PolicyClient(url) as client:
            results[i] = episode(client, INSTRUCTIONS[i], streams[i], seed=i, barrier=barrier)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert all(r is not None for r in results), "a client thread failed"
    assert max(b for _, batches in results for b in batches) > 1  # steps really were batched
    for i in range(n):
        with PolicyClient(url) as client:
            alone, batches = episode(client, INSTRUCTIONS[i], streams[i], seed=i)
        assert set(batches) == {1}
        np.testing.assert_allclose(results[i][0], alone, atol=1e-5, rtol=0)
    # and the sessions really differ (their inputs and noise do)
    assert not np.allclose(results[0][0], results[1][0], atol=1e-3)


def test_reset_starts_a_fresh_episode(servers):
    stream = observations(7, 6)
    with PolicyClient(servers["open"]) as client:
        first, _ = episode(client, INSTRUCTIONS[0], stream, seed=5)
        # an episode after a history of other steps: reset zeroes memory and queue
        episode(client, INSTRUCTIONS[1], observations(8, 5), seed=9)
        again, _ = episode(client, INSTRUCTIONS[0], stream, seed=5)
        client.reset(INSTRUCTIONS[0], seed=5)
        reply = client.step(stream[0], chunk=True)
        assert (reply.step, reply.replanned, reply.chunk.shape) == (1, True, (16, 8))
        np.testing.assert_array_equal(reply.chunk[0], reply.action)
        other_seed, _ = episode(client, INSTRUCTIONS[0], stream, seed=6)
    np.testing.assert_allclose(first, again, atol=1e-6, rtol=0)
    assert not np.allclose(first, other_seed, atol=1e-3)


def _raw_error(ws, frame) -> dict:
    ws.send(frame)
    reply = protocol.decode(ws.recv(timeout=30))
    assert reply["type"] == "error", reply
    return reply


def test_malformed_messages_get_an_error_and_the_server_goes_on(servers):
    url = servers["open"]
    good = observations(3, 4)
    with PolicyClient(url) as bystander, connect(url) as ws:
        bystander.reset(INSTRUCTIONS[2], seed=1)
        reference = [bystander.act(good[0])]
        assert protocol.decode(ws.recv(timeout=30))["type"] == "hello"
        step = {"type": "step", "observation": good[0]}
        assert _raw_error(ws, protocol.encode(step))["code"] == "no_episode"
        ws.send(protocol.encode({"type": "reset", "instruction": INSTRUCTIONS[0]}))
        assert protocol.decode(ws.recv(timeout=30))["type"] == "reset"
        assert _raw_error(ws, "a text frame")["code"] == "bad_message"
        assert _raw_error(ws, b"\xc1garbage")["code"] == "bad_message"
        assert _raw_error(ws, protocol.encode({"type": "jump"}))["code"] == "bad_message"
        short = msgpack.ExtType(protocol.ARRAY_EXT, msgpack.packb(["<f4", [8], b"\0" * 12]))
        lying = msgpack.packb({"type": "step", "observation": {"state": short}})
        assert "12 bytes" in _raw_error(ws, lying)["message"]
        bad = {
            "wrong shape": {**good[0], "state": np.zeros(7, np.float32)},
            "wrong dtype": {**good[0], "state": np.zeros(8, np.float64)},
            "missing camera": {**good[0], "image": {"side": good[0]["image"]["side"]}},
            "NaN": {**good[0], "state": np.full(8, np.nan, np.float32)},
            "image dtype": {
                **good[0],
                "image": {c: np.zeros((3, SIZE, SIZE), np.float32) for c in ("side", "wrist")},
            },
        }
        for name, obs in bad.items():
            reply = _raw_error(ws, protocol.encode({"type": "step", "observation": obs}))
            assert reply["code"] == "bad_observation", (name, reply)
        # the session that sent them goes on from its first step; the bystander's too
        ws.send(protocol.encode(step))
        reply = protocol.decode(ws.recv(timeout=30))
        assert (reply["type"], reply["step"]) == ("action", 1)
        reference += [bystander.act(obs) for obs in good[1:]]
        with pytest.raises(ServingError, match="bad_observation"):
            bystander.act(bad["NaN"])
        assert bystander.step(good[0]).step == 5
    with PolicyClient(url) as fresh:
        again, _ = episode(fresh, INSTRUCTIONS[2], good, seed=1)
    np.testing.assert_allclose(np.stack(reference), again, atol=1e-5, rtol=0)


def connect_when_free(url: str) -> PolicyClient:
    """A new session, waiting (at most 10 s) for the server to free closed ones."""
    deadline = time.monotonic() + 10
    while True:
        try:
            return PolicyClient(url).connect()
        except ServerRefusedError as err:
            assert err.status == 503 and time.monotonic() < deadline, "closed sessions stay"
            time.sleep(0.05)


def test_full_server_refuses_politely_and_a_disconnect_frees_a_slot(servers):
    url = servers["open"]
    clients = [connect_when_free(url) for _ in range(4)]
    try:
        with pytest.raises(ServerRefusedError, match="server full") as refused:
            PolicyClient(url).connect()
        assert refused.value.status == 503
        clients.pop().close()
        clients.append(connect_when_free(url))
        clients[-1].reset(INSTRUCTIONS[0])
        assert clients[-1].act(observations(0, 1)[0]).shape == (8,)
    finally:
        for c in clients:
            c.close()


def test_token_is_required_and_checked(servers, checkpoint, capsys):
    url = servers["guarded"]
    for token in (None, "wrong"):
        with pytest.raises(ServerRefusedError, match="token") as refused:
            PolicyClient(url, token=token).connect()
        assert refused.value.status == 401
    with PolicyClient(url, token=TOKEN) as client:
        client.reset(INSTRUCTIONS[0])
        assert client.act(observations(0, 1)[0]).shape == (8,)
    # beyond localhost without a token: refused before anything is loaded
    assert main(["serve", "--checkpoint", str(checkpoint), "--host", "0.0.0.0"]) == 2
    assert "requires a token" in capsys.readouterr().err


def test_idle_session_expires_and_is_never_silently_restarted(servers):
    client = PolicyClient(servers["guarded"], token=TOKEN).connect()
    first = client.session
    client.reset(INSTRUCTIONS[0])
    obs = observations(0, 1)[0]
    client.act(obs)
    time.sleep(3.0)  # > 1 s idle timeout + the expiry check period
    with pytest.raises(SessionLostError, match="expired"):
        client.act(obs)
    with pytest.raises(SessionLostError, match="reset"):  # still lost: no silent new memory
        client.act(obs)
    client.reset(INSTRUCTIONS[0])  # a new episode reconnects
    assert client.session != first and client.step(obs).step == 1
    client.close()


def test_no_reply_within_the_timeout_is_a_lost_session():
    with socket.socket() as listener:  # a real socket that never answers the handshake
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        port = listener.getsockname()[1]
        with pytest.raises(ServingTimeoutError):
            PolicyClient(f"ws://127.0.0.1:{port}", timeout_s=0.5).connect()


def test_torchrl_rollout_through_the_server_gives_the_in_process_actions(servers, checkpoint):
    T, seed = 12, 3
    policy = load_policy(checkpoint)
    local = make_env("count", image_size=SIZE, max_steps=T)
    local.append_transform(policy.make_tensordict_primer())
    local.set_seed(0)
    policy.seed(seed)
    with torch.no_grad():
        expected = local.rollout(T, policy)
    local.close()

    remote = make_env("count", image_size=SIZE, max_steps=T)
    remote.set_seed(0)
    with PolicyClient(servers["open"]) as client:
        served = remote.rollout(T, RemotePolicy(client, seed=seed))
    remote.close()
    assert served.shape == expected.shape == (T,)
    torch.testing.assert_close(served[keys.STATE], expected[keys.STATE], atol=1e-5, rtol=0)
    torch.testing.assert_close(served[keys.ACTION], expected[keys.ACTION], atol=1e-5, rtol=0)
    torch.testing.assert_close(
        served[keys.ACTION_CHUNK], expected[keys.ACTION_CHUNK], atol=1e-5, rtol=0
    )
    assert observation_from_tensordict(served[0])["state"].dtype == np.float32


@pytest.mark.parametrize("family", ["recat", "diffusion"])
def test_stepper_rows_are_their_session_alone(family):
    """In process, for both chunked policy families: a batched step of three sessions gives
    each the actions it gets alone (its own state, is_init and noise); the noise is consumed
    only when a row replans."""
    torch.manual_seed(0)
    memory = MemoryConfig(kind="recat" if family == "recat" else "none")
    policy = PolicyConfig(policy=family, preset="tiny", memory=memory).build()
    policy.set_normalization({"min": -torch.ones(8), "max": torch.ones(8)}, mode="min_max")
    stepper = SessionStepper(policy)
    store = SessionStore(max_sessions=6, idle_timeout_s=60.0)
    n, T = 3, 6
    streams = [observations(10 + i, T) for i in range(n)]

    def run(sessions, rows):
        for s, i in zip(sessions, rows, strict=True):
            s.reset(INSTRUCTIONS[i], seed=i)
        out = [[] for _ in rows]
        for t in range(T):
            obs = [stepper.check(streams[i][t]) for i in rows]
            for k, r in enumerate(stepper.step(sessions, obs)):
                out[k].append((r.action, r.replanned))
        return out

    together = run(
        [store.open(stepper.initial_state(), stepper.noise_shape) for _ in range(n)], range(n)
    )
    for i in range(n):
        alone = run([store.open(stepper.initial_state(), stepper.noise_shape)], [i])[0]
        np.testing.assert_allclose(  # DDIM's 10 U-Net passes round batched convs to ~1e-5
            np.stack([a for a, _ in together[i]]),
            np.stack([a for a, _ in alone]),
            atol=1e-5 if family == "recat" else 1e-4,
            rtol=0,
        )
        assert [r for _, r in alone] == [t % policy.queue.execute == 0 for t in range(T)]


@pytest.mark.parametrize("family", ["recat", "diffusion"])
def test_a_steady_batch_steps_on_from_its_own_next_state(family):
    """Sessions that step again together, in order, start from the last batch's next state as
    it is: the same actions as when their rows are stacked anew (here forced by swapping the
    order at every step), and the policy never writes its input (every state committed at a
    step keeps its values through the later steps)."""
    torch.manual_seed(0)
    memory = MemoryConfig(kind="recat" if family == "recat" else "none")
    policy = PolicyConfig(policy=family, preset="tiny", memory=memory).build()
    policy.set_normalization({"min": -torch.ones(8), "max": torch.ones(8)}, mode="min_max")
    store = SessionStore(max_sessions=4, idle_timeout_s=60.0)
    T, streams = 6, [observations(20 + i, 6) for i in range(2)]

    def run(swap: bool):
        stepper = SessionStepper(policy)
        pair = [store.open(stepper.initial_state(), stepper.noise_shape) for _ in range(2)]
        for i, s in enumerate(pair):
            s.reset(INSTRUCTIONS[i], seed=i)
        actions, committed = [[], []], []
        for t in range(T):
            order = [1, 0] if swap and t % 2 else [0, 1]
            obs = [stepper.check(streams[i][t]) for i in order]
            for i, r in zip(order, stepper.step([pair[i] for i in order], obs), strict=True):
                actions[i].append(r.action)
            committed += [(s.state, {k: v.clone() for k, v in s.state.items()}) for s in pair]
        for state, values in committed:
            for k, v in values.items():
                torch.testing.assert_close(state[k], v, atol=0, rtol=0, msg=f"{k} was written")
        return np.stack(actions)

    np.testing.assert_allclose(run(swap=False), run(swap=True), atol=1e-5, rtol=0)


def test_a_row_the_policy_refuses_fails_alone_in_its_batch(servers):
    """An instruction too long for the policy passes the checks and fails in the batched
    forward: the batch is rerun row by row, only that session gets the error."""
    url, stream = servers["open"], observations(21, 3)
    too_long = " ".join(["scoop"] * 400)  # more tokens than max_instruction_length
    barrier, replies = threading.Barrier(2), {}

    def run(name, instruction):
        with PolicyClient(url) as client:
            client.reset(INSTRUCTIONS[0], seed=0)
            steps = []
            for obs in stream:
                barrier.wait(timeout=60)
                try:
                    steps.append(client.step(obs, instruction=instruction).action)
                except ServingError as err:
                    steps.append(err)
            replies[name] = steps

    threads = [
        threading.Thread(target=run, args=("good", None)),
        threading.Thread(target=run, args=("bad", too_long)),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert all(isinstance(e, ServingError) and e.code == "step_failed" for e in replies["bad"])
    assert "max_instruction_length" in str(replies["bad"][0])
    with PolicyClient(url) as client:
        alone, _ = episode(client, INSTRUCTIONS[0], stream, seed=0)
    np.testing.assert_allclose(np.stack(replies["good"]), alone, atol=1e-5, rtol=0)
