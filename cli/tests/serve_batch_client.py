"""Real openpi clients against a `worldtokens serve --max-batch` (driven by cli/tests/serve.rs).

    serve_batch_client.py BATCHED_PORT ALONE_PORT PRIMARY.rgb H W WRIST.rgb H W STATE_CSV

Six clients connect to the batching server at once and send two requests each: four with the
views of one size (so the server can run them as one batch), one with smaller views (its own
geometry, so its own step), and one whose second instruction is over the compiled step's token
limit (a request that passes the server's checks and fails inside its batch: it must fail only
that client). Every request carries its own noise, state and prompt. The same requests are
then sent one at a time to the other server. Prints one JSON object: the metadata, what each
client got (actions and server_timing, or the error), and what the same requests got alone.
"""

import json
import sys
import threading

import numpy as np
from openpi_client import websocket_client_policy


def load(path, h, w):
    return np.fromfile(path, dtype=np.uint8).reshape(int(h), int(w), 3)


batched_port, alone_port = int(sys.argv[1]), int(sys.argv[2])
primary = load(*sys.argv[3:6])
wrist = load(*sys.argv[6:9])
state = np.array([float(x) for x in sys.argv[9].split(",")], dtype=np.float32)
CLIENTS, STEPS = 6, 2


def noise(seed):
    return np.random.default_rng(seed).standard_normal((8, 7)).astype(np.float32)


def request(client, step):
    obs = {
        "observation/image": primary,
        "observation/wrist_image": wrist,
        "observation/state": state * (1 + client) - 0.1 * step,
        "prompt": "pick up the cup " + "and the spoon " * client + f"step {step}",
        "noise": noise(100 * client + step),
    }
    if client == 4:
        obs["observation/image"] = np.ascontiguousarray(primary[:160, :200])
        obs["observation/wrist_image"] = np.ascontiguousarray(wrist[:120, :180])
    if client == 5 and step == 1:
        obs["prompt"] = "cup " * 300
    return obs


got = [None] * CLIENTS
barrier = threading.Barrier(CLIENTS)


def run(client):
    c = websocket_client_policy.WebsocketClientPolicy(host="localhost", port=batched_port)
    replies = []
    barrier.wait()
    for step in range(STEPS):
        try:
            r = c.infer(request(client, step))
            replies.append({"actions": r["actions"].tolist(), "server_timing": r["server_timing"]})
        except RuntimeError as e:
            replies.append({"error": str(e)})
            break
    got[client] = replies


out = {"metadata": websocket_client_policy.WebsocketClientPolicy(host="localhost", port=batched_port).get_server_metadata()}
threads = [threading.Thread(target=run, args=(i,)) for i in range(CLIENTS)]
for t in threads:
    t.start()
for t in threads:
    t.join()
out["batched"] = got
alone = websocket_client_policy.WebsocketClientPolicy(host="localhost", port=alone_port)
out["alone"] = [
    [alone.infer(request(client, step))["actions"].tolist() for step in range(STEPS) if (client, step) != (5, 1)]
    for client in range(CLIENTS)
]
print(json.dumps(out))
