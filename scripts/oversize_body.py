"""A body over the server's limit is answered, not cut off: curl, urllib and requests each post 40 MiB
(five times the default 8 MiB limit) to a step, with Content-Length and chunked, and each must read
the 413 `payload_too_large` JSON. Loopback only; every request has a timeout.

Usage: python oversize_body.py URL [API_KEY]   (scripts/fuzz-api.sh runs it with its venv's Python,
which has requests as a dependency of Schemathesis)
"""

import json
import shutil
import subprocess
import sys
import tempfile
import urllib.error
import urllib.request

import requests

BODY_BYTES = 40 << 20
TIMEOUT_S = 60


def body_chunks():
    prefix = b'{"image": "'
    yield prefix
    left = BODY_BYTES - len(prefix)
    block = b"A" * (1 << 20)
    while left > 0:
        yield block[: min(left, len(block))]
        left -= len(block)


def check(client: str, status: int, text: str) -> None:
    try:
        code = json.loads(text)["error"]["code"]
    except (ValueError, KeyError, TypeError):
        code = None
    if status != 413 or code != "payload_too_large":
        sys.exit(f"oversize body via {client}: got {status} {text[:200]!r}, want 413 payload_too_large")
    print(f"oversize body via {client}: 413 payload_too_large")


def main() -> None:
    url = sys.argv[1].rstrip("/") + "/v1/episodes/ep-none/steps"
    headers = {"Content-Type": "application/json"}
    if len(sys.argv) > 2:
        headers["Authorization"] = f"Bearer {sys.argv[2]}"
    whole = b"".join(body_chunks())

    for name, data in [("urllib, Content-Length", whole), ("urllib, chunked", body_chunks())]:
        request = urllib.request.Request(url, data=data, headers=headers, method="POST")
        try:
            with urllib.request.urlopen(request, timeout=TIMEOUT_S) as answer:
                check(name, answer.status, answer.read().decode())
        except urllib.error.HTTPError as error:
            check(name, error.code, error.read().decode())

    for name, data in [("requests, Content-Length", whole), ("requests, chunked", body_chunks())]:
        answer = requests.post(url, data=data, headers=headers, timeout=TIMEOUT_S)
        check(name, answer.status_code, answer.text)

    curl = shutil.which("curl")
    if curl is None:
        sys.exit("oversize body: curl is not installed")
    with tempfile.NamedTemporaryFile(suffix=".json") as file:
        file.write(whole)
        file.flush()
        args = [a for k, v in headers.items() for a in ("-H", f"{k}: {v}")]
        for name, extra in [
            ("curl, Content-Length, Expect: 100-continue", ["-H", "Expect: 100-continue"]),
            ("curl, Content-Length, no Expect", ["-H", "Expect:"]),
            ("curl, chunked", ["-H", "Transfer-Encoding: chunked", "-H", "Expect:"]),
        ]:
            out = subprocess.run(
                [curl, "-sS", "--max-time", str(TIMEOUT_S), "-w", "\n%{http_code}", "--data-binary", f"@{file.name}"]
                + args + extra + [url],
                capture_output=True,
                text=True,
                check=False,
            )
            if out.returncode != 0:
                sys.exit(f"oversize body via {name}: curl failed ({out.returncode}): {out.stderr.strip()}")
            text, _, status = out.stdout.rpartition("\n")
            check(name, int(status), text)


if __name__ == "__main__":
    main()
