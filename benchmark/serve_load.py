"""The challenge server under load: CLIENTS teams each send PER_CLIENT submissions at once to
a fresh `uavnav serve` on loopback, over the quick dataset, with a two-flight scenario. Prints
Markdown: how many were accepted and refused, the upload answer's latency (median, p95), the
time from upload to a final status, the scored submissions per minute, and the queue's
integrity at the end.

    python3 benchmark/serve_load.py UAVNAV DATASET MODEL [CLIENTS] [PER_CLIENT] [WORKERS]
"""
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def request(method, url, token=None, body=None, kind=None):
    req = urllib.request.Request(url, data=body, method=method)
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    if kind:
        req.add_header("Content-Type", kind)
    try:
        with urllib.request.urlopen(req, timeout=120) as r:
            return r.status, json.loads(r.read() or b"null")
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"null")


def multipart(phase, name, data):
    boundary = "load-boundary-51c2"
    body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"phase\"\r\n\r\n{phase}\r\n"
            f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"{name}\"\r\n\r\n").encode()
    body += data + f"\r\n--{boundary}--\r\n".encode()
    return f"multipart/form-data; boundary={boundary}", body


def quantile(values, q):
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))]


def main(uavnav, dataset, model, clients=10, per_client=5, workers=2):
    clients, per_client, workers = int(clients), int(per_client), int(workers)
    work = tempfile.mkdtemp(prefix="serve-load-")
    try:
        port = free_port()
        scenario = os.path.abspath("benchmark/scenarios/serve_load.toml")
        config = os.path.join(work, "challenge.toml")
        with open(config, "w") as f:
            f.write(f'dataset = "{os.path.abspath(dataset)}"\nstate = "state"\naddress = "127.0.0.1:{port}"\n'
                    f'workers = {workers}\n\n[[phases]]\nname = "dev"\nscenario = "{scenario}"\n'
                    f'per_day = {per_client}\n')
        run = lambda *args: subprocess.run([uavnav, *args, "--config", config], check=True,  # noqa: E731
                                           capture_output=True, text=True).stdout
        run("serve", "init")
        tokens = [run("serve", "team", "add", f"team {i}").strip() for i in range(clients)]
        server = subprocess.Popen([uavnav, "serve", "--config", config], stderr=subprocess.PIPE, text=True)
        first = server.stderr.readline()
        if not first.startswith("serving"):
            sys.exit(f"the server did not start: {first}")
        threading.Thread(target=server.stderr.read, daemon=True).start()
        url = f"http://127.0.0.1:{port}"
        data = open(model, "rb").read()
        answers, lock = [], threading.Lock()

        def client(token):
            for _ in range(per_client):
                kind, body = multipart("dev", os.path.basename(model), data)
                t0 = time.monotonic()
                status, answer = request("POST", f"{url}/api/submissions", token, body, kind)
                with lock:
                    answers.append((token, status, answer, t0, time.monotonic() - t0))

        started = time.monotonic()
        threads = [threading.Thread(target=client, args=(t,)) for t in tokens]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        uploaded = time.monotonic() - started
        accepted = [(tok, a["id"], t0) for tok, s, a, t0, _ in answers if s == 202]
        finals, statuses = {}, {}
        while len(finals) < len(accepted):
            for token, sid, t0 in accepted:
                if sid in finals:
                    continue
                status, body = request("GET", f"{url}/api/submissions/{sid}", token)
                if status == 200 and body["status"] in ("scored", "failed"):
                    finals[sid] = time.monotonic() - t0
                    statuses[sid] = (body["status"], body["attempts"])
            if time.monotonic() - started > 3600:
                sys.exit("some submissions never finished")
            time.sleep(0.2)
        total = time.monotonic() - started
        server.terminate()
        server.wait(timeout=60)
        status_text = run("serve", "status")
        latencies = [1000 * lat for *_, lat in answers]
        scored = sum(1 for s, _ in statuses.values() if s == "scored")
        once = all(a == 1 for _, a in statuses.values())
        print(f"{clients} clients at once, {per_client} submissions each of `{os.path.basename(model)}` "
              f"({len(data)} bytes), {workers} worker(s), scenario `serve_load` (2 flights), dataset `{dataset}`.")
        print()
        print("| figure | value |")
        print("|---|---|")
        print(f"| submissions sent | {len(answers)} |")
        print(f"| accepted (202) | {len(accepted)} |")
        print(f"| refused (any 4xx) | {sum(1 for _, s, *_ in answers if 400 <= s < 500)} |")
        print(f"| upload answer, median / p95 (ms) | {statistics.median(latencies):.1f} / {quantile(latencies, 0.95):.1f} |")
        print(f"| all uploads answered (s) | {uploaded:.2f} |")
        print(f"| upload to final status, median / p95 (s) | {statistics.median(finals.values()):.1f} / "
              f"{quantile(list(finals.values()), 0.95):.1f} |")
        print(f"| scored | {scored} (each once: {'yes' if once else 'no'}) |")
        print(f"| scored per minute | {60 * scored / total:.1f} |")
        print(f"| database at the end | {' '.join(status_text.split())} |")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    main(*sys.argv[1:])
