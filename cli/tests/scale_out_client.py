"""Eight real openpi clients through haproxy to two `worldtokens serve` (driven by
cli/tests/scale_out.rs); one server is killed while they run.

    scale_out_client.py FRONT_PORT STATS_PORT KILL_PID KILL_NAME SURVIVOR_PORT PRIMARY.rgb H W WRIST.rgb H W STATE_CSV

Waits until haproxy's stats say both servers are UP, then runs 8 clients of 5 requests each (every
request its own noise and state). Once 8 requests are answered, the server KILL_PID (haproxy's
server KILL_NAME) gets SIGKILL. A client whose request fails reconnects through haproxy and sends
the same request again, as a robot's controller would. Then it waits until the stats say
KILL_NAME is DOWN, and sends each request again straight to the surviving server, for the actions
every reply must equal. Prints one JSON object.
"""

import csv
import io
import json
import os
import signal
import sys
import threading
import time
import urllib.request

import numpy as np
from openpi_client import websocket_client_policy


def load(path, h, w):
    return np.fromfile(path, dtype=np.uint8).reshape(int(h), int(w), 3)


front, stats_port, kill_pid, kill_name, survivor = sys.argv[1:6]
primary = load(*sys.argv[6:9])
wrist = load(*sys.argv[9:12])
state = np.array([float(x) for x in sys.argv[12].split(",")], dtype=np.float32)
CLIENTS, REQUESTS = 8, 5


def servers():
    """haproxy's view: {server name: status} of the policy backend."""
    with urllib.request.urlopen(f"http://127.0.0.1:{stats_port}/stats;csv", timeout=5) as r:
        text = r.read().decode().lstrip("# ")
    return {
        row["svname"]: row["status"]
        for row in csv.DictReader(io.StringIO(text))
        if row["pxname"] == "policy" and row["svname"] not in ("FRONTEND", "BACKEND")
    }


def wait_for(what, ok, seconds=30):
    until = time.monotonic() + seconds
    while True:
        s = servers()
        if ok(s):
            return s
        if time.monotonic() > until:
            raise SystemExit(f"haproxy never showed {what}: {s}")
        time.sleep(0.2)


def request(client, k):
    return {
        "observation/image": primary,
        "observation/wrist_image": wrist,
        "observation/state": state * (1 + client) + 0.1 * k,
        "prompt": f"pick up cup {client}",
        "noise": np.random.default_rng(100 * client + k).standard_normal((8, 7)).astype(np.float32),
    }


wait_for("both servers UP", lambda s: len(s) == 2 and all(v == "UP" for v in s.values()))
lock = threading.Lock()
answered = [0]
killed = threading.Event()
results = [[None] * REQUESTS for _ in range(CLIENTS)]
retries = [0] * CLIENTS
errors = []


def run(client):
    policy = None
    for k in range(REQUESTS):
        for attempt in range(30):
            try:
                if policy is None:
                    policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=int(front))
                results[client][k] = policy.infer(request(client, k))["actions"].tolist()
                break
            except Exception as e:  # noqa: BLE001 - a lost server: reconnect and resend
                policy = None
                retries[client] += 1
                if attempt == 29:
                    with lock:
                        errors.append(f"client {client} request {k}: {e!r}")
                time.sleep(0.2)
        with lock:
            answered[0] += 1
            if answered[0] == CLIENTS and not killed.is_set():
                os.kill(int(kill_pid), signal.SIGKILL)
                killed.set()


threads = [threading.Thread(target=run, args=(c,)) for c in range(CLIENTS)]
for t in threads:
    t.start()
for t in threads:
    t.join()
after = wait_for(f"{kill_name} DOWN", lambda s: s.get(kill_name) == "DOWN")
direct = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=int(survivor))
alone = [[direct.infer(request(c, k))["actions"].tolist() for k in range(REQUESTS)] for c in range(CLIENTS)]
print(json.dumps({"results": results, "alone": alone, "retries": retries, "errors": errors, "servers": after}))
