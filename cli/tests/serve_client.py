"""The real openpi client against `worldtokens serve` (driven by cli/tests/serve.rs).

    serve_client.py PORT PRIMARY.rgb H W WRIST.rgb H W STATE_CSV

Prints one JSON object: the metadata, the actions of two steps, the server timing, what the error
path raised, and what concurrent clients got against what the same requests got one at a time.
"""

import json
import sys
import threading
import time

import numpy as np
from openpi_client import msgpack_numpy, websocket_client_policy
from websockets.sync.client import connect


def load(path, h, w):
    return np.fromfile(path, dtype=np.uint8).reshape(int(h), int(w), 3)


port = int(sys.argv[1])
primary = load(*sys.argv[2:5])
wrist = load(*sys.argv[5:8])
state = np.array([float(x) for x in sys.argv[8].split(",")], dtype=np.float32)
obs = {
    "observation/image": primary,
    "observation/wrist_image": wrist,
    "observation/state": state,
    "prompt": "put the black bowl on the plate",
}

client = websocket_client_policy.WebsocketClientPolicy(host="localhost", port=port)
out = {"metadata": client.get_server_metadata()}
first = client.infer(obs)
second = client.infer(obs)
out["actions"] = first["actions"].tolist()
out["dtype"] = str(first["actions"].dtype)
out["shape"] = list(first["actions"].shape)
out["server_timing"] = [first["server_timing"], second["server_timing"]]
out["policy_timing"] = first.get("policy_timing")

try:
    client.infer({"observation/image": primary, "prompt": "no wrist view"})
    out["error"] = None
except RuntimeError as e:
    out["error"] = str(e)

# Two clients at once, each with its own connection, views of other sizes (their own compiled
# steps), prompt and noise, three requests each; a third client leaves in the middle of its step.
# Every reply must equal what the same request got alone, so replies mixed up between clients fail.
shape = out["shape"]
def noise(seed):
    return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)
requests = [
    [dict(obs, noise=noise(10 + k)) for k in range(3)],
    [
        {
            "observation/image": np.ascontiguousarray(primary[:160, :200]),
            "observation/wrist_image": np.ascontiguousarray(wrist[:120, :180]),
            "observation/state": -state,
            "prompt": f"open the drawer {k}",
            "noise": noise(20 + k),
        }
        for k in range(3)
    ],
]
# The error closed `client`'s connection (openpi's error path), so a new one.
client = websocket_client_policy.WebsocketClientPolicy(host="localhost", port=port)
alone = [[client.infer(r)["actions"].tolist() for r in reqs] for reqs in requests]
results = [None, None]


def run(i):
    c = websocket_client_policy.WebsocketClientPolicy(host="localhost", port=port)
    results[i] = [c.infer(r)["actions"].tolist() for r in requests[i]]


def leave():
    ws = connect(f"ws://localhost:{port}", compression=None, max_size=None)
    ws.recv()  # the metadata
    big = dict(obs, **{"observation/image": np.zeros((300, 260, 3), np.uint8)})
    ws.send(msgpack_numpy.Packer().pack(big))
    time.sleep(0.05)
    ws.close()


threads = [threading.Thread(target=run, args=(i,)) for i in range(2)] + [threading.Thread(target=leave)]
for t in threads:
    t.start()
for t in threads:
    t.join()
out["alone"] = alone
out["concurrent"] = results
out["after"] = client.infer(requests[0][0])["actions"].tolist()
print(json.dumps(out))
