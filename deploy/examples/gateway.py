#!/usr/bin/env python3
"""Example thermostat gateway for bldgctl (standard library only).

Posts 5-minute telemetry from a CSV file (header ``ts,t_in_c,t_out_c,q_sol_wm2,p_hp_kw,
p_bh_kw`` and optionally ``defrost``; timestamps ISO 8601 with an offset) in batches, then
reads the action to apply, and prints a JSON summary on stdout.

    BLDGCTL_API_KEY=bldg_... python gateway.py --url http://127.0.0.1:8080 --csv day.csv

The key is read from the environment (never from the command line, where other users of
the machine could see it). Without ``--building`` it uses the short paths, which serve a
daemon with exactly one building. Re-running is safe: resent samples count as duplicates.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any


class GatewayError(RuntimeError):
    """The daemon refused a request or could not be reached."""


def request(
    method: str,
    url: str,
    key: str,
    *,
    body: bytes | None = None,
    content_type: str | None = None,
    etag: str | None = None,
    retries: int = 3,
    timeout_s: float = 30.0,
) -> tuple[int, dict[str, str], bytes]:
    """One HTTP request with a bounded retry on connection errors and 5xx answers."""
    headers = {"Authorization": f"Bearer {key}", "Accept": "application/json"}
    if content_type:
        headers["Content-Type"] = content_type
    if etag:
        headers["If-None-Match"] = etag
    for attempt in range(retries + 1):
        req = urllib.request.Request(url, data=body, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=timeout_s) as resp:
                return resp.status, dict(resp.headers.items()), resp.read()
        except urllib.error.HTTPError as err:
            if err.code == 304:
                return 304, dict(err.headers.items()), b""
            if err.code < 500 or attempt == retries:
                detail = err.read().decode("utf-8", "replace")
                raise GatewayError(f"{method} {url}: HTTP {err.code}: {detail}") from None
        except (urllib.error.URLError, OSError) as err:
            if attempt == retries:
                raise GatewayError(f"{method} {url}: {err}") from None
        time.sleep(min(2.0**attempt, 10.0))
    raise GatewayError(f"{method} {url}: no answer")


def post_csv(base: str, key: str, csv_path: Path, batch: int) -> dict[str, int]:
    """Post the CSV in batches of ``batch`` rows (0: all in one request); summed counts."""
    lines = csv_path.read_text(encoding="utf-8").splitlines()
    header, rows = lines[0], [line for line in lines[1:] if line.strip()]
    size = batch if batch > 0 else max(len(rows), 1)
    totals = {"posted": 0, "accepted": 0, "duplicates": 0, "rejected": 0}
    for start in range(0, len(rows), size):
        chunk = "\n".join([header, *rows[start : start + size]]) + "\n"
        _, _, raw = request(
            "POST", f"{base}/telemetry", key, body=chunk.encode(), content_type="text/csv"
        )
        answer = json.loads(raw)
        totals["posted"] += len(rows[start : start + size])
        for name in ("accepted", "duplicates", "rejected"):
            totals[name] += int(answer[name])
        for rejection in answer.get("rejections", []):
            print(
                f"rejected row {start + rejection['index']}: {rejection['reason']}", file=sys.stderr
            )
    return totals


def read_action(base: str, key: str, etag: str | None = None) -> tuple[dict[str, Any] | None, str]:
    """The current action (None when unchanged since ``etag``) and its ETag."""
    status, headers, raw = request("GET", f"{base}/action", key, etag=etag)
    new_etag = headers.get("ETag", headers.get("etag", ""))
    return (None if status == 304 else json.loads(raw)), new_etag


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="http://127.0.0.1:8080", help="The daemon's base URL.")
    parser.add_argument("--building", help="Building id (default: the daemon's only building).")
    parser.add_argument("--csv", type=Path, help="5-minute telemetry to post first.")
    parser.add_argument("--batch", type=int, default=12, help="Rows per request (0: all).")
    parser.add_argument("--key-env", default="BLDGCTL_API_KEY", help="Variable holding the key.")
    args = parser.parse_args(argv)
    key = os.environ.get(args.key_env, "").strip()
    if not key:
        print(f"error: set {args.key_env} to a gateway API key", file=sys.stderr)
        return 2
    base = args.url.rstrip("/")
    if args.building:
        base = f"{base}/v1/buildings/{args.building}"
    try:
        summary: dict[str, Any] = {}
        if args.csv is not None:
            summary["telemetry"] = post_csv(base, key, args.csv, args.batch)
        action, etag = read_action(base, key)
        unchanged, _ = read_action(base, key, etag)  # revalidation: 304, no body
        summary["action"] = action
        summary["revalidated_unchanged"] = unchanged is None
    except (GatewayError, OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
