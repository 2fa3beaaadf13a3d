"""The Python module on the tiny preset: the same actions as `worldtokens act` for the same inputs
and seed; openpi's `infer`; bad input raises with the engine's message; a step releases the GIL;
the LeRobot-style queue and its image layout; two threads on one policy. Needs the CLI binary (WORLDTOKENS_BIN, default target/debug/worldtokens)
to synthesize the preset and run `act`."""

import json
import os
import pathlib
import subprocess
import threading
import time

import numpy as np
import pytest

import worldtokens

ROOT = pathlib.Path(__file__).resolve().parents[2]
BIN = os.environ.get("WORLDTOKENS_BIN", str(ROOT / "target" / "debug" / "worldtokens"))
ASSETS = ROOT / "models" / "assets"
VIEWS = [ASSETS / "primary_224x224.png", ASSETS / "wrist_300x200.png"]
STATE = [0.1, -0.2, 0.3, 0.0, 0.5, -0.6, 1.0]
INSTRUCTION = "put the black bowl on the plate"


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("pkg") / "tiny"
    subprocess.run([BIN, "synth", "--preset", "tiny", "--out", str(out)], check=True, capture_output=True)
    return out


@pytest.fixture(scope="session")
def policy(tiny):
    return worldtokens.Policy(str(tiny), software=True)


def cli_actions(tiny, seed):
    args = [BIN, "--software", "act", "--json", "--model", str(tiny), "--instruction", INSTRUCTION,
            f"--state={','.join(map(str, STATE))}", "--seed", str(seed)]
    for v in VIEWS:
        args += ["--image", str(v)]
    out = subprocess.run(args, check=True, capture_output=True, text=True).stdout
    return np.array(json.loads(out)["actions"], dtype=np.float32)


def test_actions_equal_the_cli_for_the_same_inputs_and_seed(policy, tiny):
    images = [worldtokens.load_image(str(v)) for v in VIEWS]
    assert images[0].shape == (224, 224, 3) and images[1].shape == (200, 300, 3) and images[0].dtype == np.uint8
    got = policy.act(images, INSTRUCTION, state=np.array(STATE), seed=3)
    assert got.shape == (8, 7) and got.dtype == np.float32
    np.testing.assert_array_equal(got, cli_actions(tiny, 3))
    assert not np.array_equal(got, policy.act(images, INSTRUCTION, state=np.array(STATE), seed=4))
    t = policy.timing
    assert t["infer_ms"] > 0 and {"vision_ms", "text_ms", "adapter_ms", "head_ms"} <= set(t)


def test_infer_follows_openpi(policy):
    images = [worldtokens.load_image(str(v)) for v in VIEWS]
    noise = np.linspace(-1, 1, 56, dtype=np.float32).reshape(8, 7)
    obs = {"observation/image": images[0], "observation/wrist_image": images[1],
           "observation/state": STATE, "prompt": INSTRUCTION, "noise": noise}
    out = policy.infer(obs)
    np.testing.assert_array_equal(out["actions"], policy.act(images, INSTRUCTION, state=STATE, noise=noise))
    assert out["policy_timing"]["infer_ms"] > 0
    policy.reset()
    meta = policy.metadata
    assert meta["cameras"] == ["primary", "wrist"] and (meta["action_horizon"], meta["action_dim"]) == (8, 7)
    assert meta["random_weights"] is True


def test_a_quantized_file_acts_like_the_cli(tiny, tmp_path):
    # convert --quantize int4 writes integers the module opens unchanged; the same as the CLI's
    # actions on that file, and as quantizing while loading (dtype="int4-g32").
    q = tmp_path / "tiny-int4.wt.safetensors"
    subprocess.run([BIN, "convert", str(tiny), "--out", str(q), "--quantize", "int4", "--group", "32"],
                   check=True, capture_output=True)
    images = [worldtokens.load_image(str(v)) for v in VIEWS]
    got = worldtokens.Policy(str(q), software=True).act(images, INSTRUCTION, state=np.array(STATE), seed=3)
    np.testing.assert_array_equal(got, cli_actions(q, 3))
    on_load = worldtokens.Policy(str(tiny), software=True, dtype="int4-g32")
    np.testing.assert_array_equal(got, on_load.act(images, INSTRUCTION, state=np.array(STATE), seed=3))


def test_bad_input_raises_with_the_engine_message(policy):
    img = worldtokens.load_image(str(VIEWS[0]))
    with pytest.raises(ValueError, match="2 cameras"):
        policy.act([img], INSTRUCTION, state=STATE)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        policy.act([img[:, :, :2].copy(), img], INSTRUCTION, state=STATE)
    with pytest.raises(ValueError, match="needs a state"):
        policy.act([img, img], INSTRUCTION)
    with pytest.raises(ValueError, match="noise must be"):
        policy.act([img, img], INSTRUCTION, state=STATE, noise=np.zeros((7, 8), np.float32))
    with pytest.raises(KeyError):
        policy.infer({"prompt": "x"})
    with pytest.raises(ValueError):
        worldtokens.load_image("/no/such/file.png")
    # Still usable.
    assert policy.act([img, img], INSTRUCTION, state=STATE).shape == (8, 7)


def test_a_step_releases_the_gil(policy):
    images = [worldtokens.load_image(str(v)) for v in VIEWS]
    ticks, stop = [0], threading.Event()

    def spin():
        while not stop.is_set():
            ticks[0] += 1
            time.sleep(0.001)

    t = threading.Thread(target=spin)
    t.start()
    before = ticks[0]
    start = time.perf_counter()
    policy.act(images, INSTRUCTION, state=STATE)
    elapsed = time.perf_counter() - start
    during = ticks[0] - before
    stop.set()
    t.join()
    # With the GIL held for the whole step the other thread could not tick at all (a liveness
    # check, not a rate: a loaded machine may tick slowly).
    assert during >= 3, f"{during} ticks in {elapsed * 1e3:.0f} ms"


def test_chunked_policy_queues_the_chunk(policy):
    images = [worldtokens.load_image(str(v)) for v in VIEWS]
    chw = [np.transpose(i, (2, 0, 1))[None].astype(np.float32) / 255.0 for i in images]  # LeRobot's layout
    batch = {"observation.images.image": chw[0], "observation.images.wrist_image": chw[1],
             "observation.state": np.array([STATE], np.float32), "task": [INSTRUCTION]}
    cp = worldtokens.ChunkedPolicy(policy, ["observation.images.image", "observation.images.wrist_image"], n_action_steps=3)
    cp.reset()
    first = [cp.select_action(batch) for _ in range(3)]
    assert all(a.shape == (7,) for a in first)
    assert len(cp._queue) == 0
    cp.select_action(batch)
    assert len(cp._queue) == 2, "a new chunk is predicted only when the queue runs dry"
    # The LeRobot layout comes back as the very pixels: (C, H, W) floats of the 300x200 view, whose
    # height and width differ, so a transpose that swapped them would fail here.
    for img, lerobot in zip(images, chw):
        np.testing.assert_array_equal(worldtokens.lerobot._image(lerobot), img)
        np.testing.assert_array_equal(worldtokens.lerobot._image(img[None]), img)


def test_two_threads_on_one_policy_get_their_own_actions(policy):
    # Different views, instructions, states and seeds per thread: each thread's actions must be
    # the ones the same call gives alone, so replies crossed between threads fail.
    images = [worldtokens.load_image(str(v)) for v in VIEWS]
    small = [np.ascontiguousarray(i[:120, :160]) for i in images]
    calls = [
        (images, INSTRUCTION, np.array(STATE), 11),
        (small, "open the drawer", -np.array(STATE), 12),
    ]
    alone = [policy.act(v, text, state=s, seed=seed) for v, text, s, seed in calls]
    assert not np.array_equal(alone[0], alone[1])
    got = [[None] * 3, [None] * 3]

    def run(i):
        v, text, s, seed = calls[i]
        for k in range(3):
            got[i][k] = policy.act(v, text, state=s, seed=seed)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in range(2):
        for k in range(3):
            np.testing.assert_array_equal(got[i][k], alone[i], err_msg=f"thread {i} call {k}")


def test_a_batch_gives_each_observation_its_own_actions(policy):
    images = [worldtokens.load_image(str(v)) for v in VIEWS]
    flipped = [np.ascontiguousarray(i[::-1]) for i in images]
    observations = [
        {"images": images, "instruction": INSTRUCTION, "state": np.array(STATE), "seed": 1},
        {"images": flipped, "instruction": "go", "state": np.array(STATE) * 0.5, "seed": 2},
        {"images": images, "instruction": "", "state": np.zeros(7), "noise": np.ones((8, 7), dtype=np.float32)},
    ]
    got = policy.act_batch(observations)
    assert got.shape == (3, 8, 7) and got.dtype == np.float32
    for k, o in enumerate(observations):
        alone = policy.act(o["images"], o["instruction"], state=o["state"], seed=o.get("seed"), noise=o.get("noise"))
        # Within the engine's f32 bound (models/tests/batch.rs): a row in a batch and alone differ
        # only in the order of some f32 sums.
        bound = 2e-5 * float(np.sqrt(np.mean(alone.astype(np.float64) ** 2)))
        np.testing.assert_allclose(got[k], alone, rtol=0, atol=bound)
    assert not np.allclose(got[0], got[1])
    # openpi's infer takes a list too; a bad observation raises naming its index.
    obs = {"observation/image": images[0], "observation/wrist_image": images[1],
           "observation/state": np.array(STATE), "prompt": INSTRUCTION}
    assert policy.infer([obs, obs])["actions"].shape == (2, 8, 7)
    with pytest.raises(ValueError, match="observation 1: .*state has 3 values"):
        policy.act_batch([observations[0], {**observations[1], "state": np.zeros(3)}])


def test_prev_actions_guide_the_chunk_and_bad_ones_raise(policy):
    images = [worldtokens.load_image(str(v)) for v in VIEWS]
    state = np.array(STATE, np.float32)
    plain = policy.act(images, INSTRUCTION, state=state, seed=3)
    target = plain + 0.5
    guided = policy.act(images, INSTRUCTION, state=state, seed=3, prev_actions=target[:6], inference_delay=2,
                        prefix_schedule="linear")
    gap = lambda a: np.abs(a[:2] - target[:2]).max()  # noqa: E731
    assert gap(guided) < 0.2 * gap(plain), (gap(guided), gap(plain))
    with pytest.raises(ValueError, match="previous actions must be"):
        policy.act(images, INSTRUCTION, state=state, prev_actions=np.zeros((3, 5), np.float32))
    with pytest.raises(ValueError, match="prefix horizon is 4"):
        policy.act(images, INSTRUCTION, state=state, prev_actions=target[:3], prefix_horizon=4)
    with pytest.raises(ValueError, match="unknown prefix schedule"):
        policy.act(images, INSTRUCTION, state=state, prev_actions=target[:3], prefix_schedule="cosine")
    with pytest.raises(ValueError, match="one observation per step"):
        policy.act_batch([{"images": images, "instruction": INSTRUCTION, "state": state, "prev_actions": target}])


def test_the_realtime_controller_continues_the_previous_plan(policy):
    # A fake robot clock: one step() is one control period, and a chunk in flight is let arrive
    # after exactly two periods (wait()), so the loop is deterministic: the delay measured is 3
    # periods (the request's, and two more), and from the second request on d = 3 is what the
    # next chunk is guided with. Guided, the rows a new chunk has for the periods already executed
    # match what the robot executed; plain, they do not.
    images = [worldtokens.load_image(str(v)) for v in VIEWS]
    gaps = {}
    for guided in (True, False):
        c = worldtokens.RealTimeController(policy, control_hz=20, execution_horizon=3, guided=guided)
        for seed in range(14):
            # A new observation (here: a new seed) each period, as a robot's camera gives.
            c.step({"images": images, "instruction": INSTRUCTION, "state": np.array(STATE, np.float32), "seed": seed})
            if c.periods_in_flight == 2:
                c.wait()
        assert c.misses == 0 and len(c.executed) == 14
        assert c.delays and all(d == 3 for d in c.delays), c.delays
        worst = 0.0
        for (start, chunk), _ in zip(c.history[2:], range(10)):
            executed = np.array(c.executed[start - 1:start - 1 + 3])  # periods start .. start + 2
            worst = max(worst, float(np.abs(chunk[:3] - executed).max()))
        gaps[guided] = worst
    assert gaps[True] < 0.25 * gaps[False], gaps


def test_the_realtime_controller_keeps_its_rate_on_a_fake_clock(policy):
    now, slept = [0.0], []

    def sleep(dt):
        slept.append(dt)
        now[0] += dt

    images = [worldtokens.load_image(str(v)) for v in VIEWS]
    obs = {"images": images, "instruction": INSTRUCTION, "state": np.array(STATE, np.float32)}
    done = []
    c = worldtokens.RealTimeController(policy, control_hz=10, execution_horizon=4, clock=lambda: now[0], sleep=sleep)
    assert c.run(lambda: obs, done.append, periods=5) == 0
    assert len(done) == 5 and all(a.shape == (7,) for a in done)
    assert np.allclose(slept, 0.1) and abs(now[0] - 0.5) < 1e-9
    with pytest.raises(ValueError, match="execution_horizon is 9"):
        worldtokens.RealTimeController(policy, control_hz=10, execution_horizon=9)
