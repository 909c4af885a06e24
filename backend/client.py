"""Record a run from your own training script: the run appears on the DexStudio dashboard with
its curves, status and downloadable policy, like the runs DexStudio's workers execute.

    from backend.client import Client

    client = Client("http://127.0.0.1:8000", token="…")  # a researcher token
    with client.start_run(task="relocate", algo="my-sac", iterations=50, seed=0,
                          config={"lr": 3e-4}, tags=["baseline"]) as run:
        for it in range(1, 51):
            ...  # your training
            run.log(it, success_rate=0.4, return_mean=812.0)
            if run.cancel_requested:  # someone pressed Cancel on the run page
                break
        run.upload_policy(policy)  # a backend.learn.networks.GaussianMLPPolicy or a .pt file
    # leaving the block ends the run: succeeded, cancelled, or failed with the exception

Only the standard library is used for HTTP. Errors from the server raise `ClientError` with
its status and message.
"""

from __future__ import annotations

import io
import json
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from types import TracebackType
from typing import Any

__all__ = ["Client", "ClientError", "RecordedRun"]


class ClientError(RuntimeError):
    """The server refused a request (status and its detail) or could not be reached."""

    def __init__(self, status: int | None, message: str) -> None:
        super().__init__(f"{status}: {message}" if status else message)
        self.status = status


class Client:
    """A DexStudio server, as a researcher token sees it."""

    def __init__(self, url: str, token: str, *, timeout_s: float = 30.0) -> None:
        self.url = url.rstrip("/")
        self.token = token
        self.timeout_s = timeout_s

    def request(self, method: str, path: str, body: Any = None, *,
                params: dict[str, Any] | None = None, headers: dict[str, str] | None = None,
                raw: bytes | None = None) -> Any:
        """One API call; returns the decoded JSON answer (None for 204)."""
        url = self.url + path
        query = {k: v for k, v in (params or {}).items() if v is not None}
        if query:
            url += "?" + urllib.parse.urlencode(query)
        data = raw
        all_headers = {"Authorization": f"Bearer {self.token}", **(headers or {})}
        if body is not None:
            data = json.dumps(body).encode()
            all_headers["Content-Type"] = "application/json"
        elif raw is not None:
            all_headers["Content-Type"] = "application/octet-stream"
        req = urllib.request.Request(url, data=data, method=method, headers=all_headers)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as response:
                payload = response.read()
        except urllib.error.HTTPError as exc:
            raise ClientError(exc.code, _detail(exc.read())) from None
        except urllib.error.URLError as exc:
            raise ClientError(None, f"cannot reach {self.url}: {exc.reason}") from None
        return json.loads(payload) if payload else None

    def start_run(self, *, task: str, algo: str, iterations: int, seed: int = 0,
                  name: str = "", config: dict[str, Any] | None = None,
                  demo_ids: list[int] | None = None, tags: list[str] | None = None,
                  notes: str = "", group_id: str | None = None,
                  lease_seconds: float = 600.0,
                  task_overrides: dict[str, Any] | None = None) -> RecordedRun:
        """Create the run (running, on the dashboard at once). `task_overrides`: the task
        settings the script trains with, e.g. {"control": "velocity"}."""
        answer = self.request("POST", "/api/runs/record", {
            "task": task, "algo": algo, "iterations": iterations, "seed": seed, "name": name,
            "config": config or {}, "demo_ids": demo_ids or [], "tags": tags or [],
            "notes": notes, "group_id": group_id, "lease_seconds": lease_seconds,
            "task_overrides": task_overrides or {}})
        return RecordedRun(self, answer["run"], answer["run_key"], lease_seconds)

    def run(self, run_id: int) -> dict[str, Any]:
        return self.request("GET", f"/api/runs/{int(run_id)}")


class RecordedRun:
    """One run being recorded; a context manager that ends it on exit."""

    def __init__(self, client: Client, record: dict[str, Any], run_key: str,
                 lease_seconds: float) -> None:
        self.client = client
        self.record = record
        self.id = int(record["id"])
        self.cancel_requested = False
        self._headers = {"X-Run-Key": run_key}
        self._lease = lease_seconds
        self._ended = False

    def log(self, iteration: int, **metrics: float | None) -> None:
        """Record one iteration's metrics (`iteration` 1, 2, ...). Names the dashboard plots:
        success_rate, return_mean/min/max, eval_return_mean, learned_reward_mean, disc_loss,
        entropy, kl, samples, wall_time_s (others are kept too)."""
        answer = self.client.request(
            "POST", f"/api/runs/{self.id}/record/metrics",
            {"metrics": [{"iteration": int(iteration), **metrics}]},
            params={"lease_seconds": self._lease}, headers=self._headers)
        self.cancel_requested = bool(answer["cancel_requested"])

    def upload_policy(self, policy: Any, *, which: str = "final", iteration: int | None = None,
                      success_rate: float | None = None) -> None:
        """Upload the policy: a GaussianMLPPolicy, a DexStudio policy file path, or its bytes."""
        if isinstance(policy, bytes):
            data = policy
        elif isinstance(policy, str | Path):
            data = Path(policy).read_bytes()
        else:
            import torch

            from backend.learn.export import policy_to_dict

            buffer = io.BytesIO()
            torch.save(policy_to_dict(policy, task=self.record["task"]), buffer)
            data = buffer.getvalue()
        self.client.request("PUT", f"/api/runs/{self.id}/record/policy", raw=data,
                            params={"which": which, "iteration": iteration,
                                    "success_rate": success_rate, "lease_seconds": self._lease},
                            headers=self._headers)

    def end(self, status: str = "succeeded", error: str | None = None) -> dict[str, Any]:
        """Set the final status (succeeded, failed or cancelled)."""
        answer = self.client.request("POST", f"/api/runs/{self.id}/record/end",
                                     {"status": status, "error": error}, headers=self._headers)
        self._ended = True
        return answer

    def __enter__(self) -> RecordedRun:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._ended:
            return
        if exc is not None:
            self.end("failed", f"{type(exc).__name__}: {exc}"[:2000])
        else:
            self.end("cancelled" if self.cancel_requested else "succeeded")


def _detail(payload: bytes) -> str:
    try:
        body = json.loads(payload)
    except ValueError:
        return payload.decode(errors="replace")[:500]
    detail = body.get("detail", body) if isinstance(body, dict) else body
    return detail if isinstance(detail, str) else json.dumps(detail, ensure_ascii=False)[:2000]
