"""The real openpi client against `worldtokens serve` (driven by cli/tests/serve.rs).

    serve_client.py PORT PRIMARY.rgb H W WRIST.rgb H W STATE_CSV

Prints one JSON object: the metadata, the actions of two steps, the server timing, what the error
path raised, and the actions two concurrent clients got.
"""

import json
import sys
import threading

import numpy as np
from openpi_client import websocket_client_policy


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

# Two clients at once, each with its own connection; explicit noise makes them comparable.
noise = np.linspace(-1.0, 1.0, out["shape"][0] * out["shape"][1], dtype=np.float32).reshape(out["shape"])
results = [None, None]


def run(i):
    c = websocket_client_policy.WebsocketClientPolicy(host="localhost", port=port)
    results[i] = c.infer(dict(obs, noise=noise))["actions"].tolist()


threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
for t in threads:
    t.start()
for t in threads:
    t.join()
out["concurrent"] = results
print(json.dumps(out))
