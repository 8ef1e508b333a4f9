"""The one client of the participant and admin JSON APIs, over any httpx-style client.

``client`` is an ``httpx.Client`` with the server's ``base_url`` or a Starlette ``TestClient``
of the app in this process (``in_process_client``): the dry runs, the API tests' helpers and
``scripts/bench_server.py`` drive participants through ``ParticipantApi``, and call the admin
API through ``AdminApi``.
"""

from __future__ import annotations

import time
import warnings
from typing import Any

API = "/api/v1"
ADMIN_API = f"{API}/admin"


class ApiError(RuntimeError):
    """The server answered a request with an error status (4xx or 5xx)."""


def ok(response: Any, what: str) -> Any:  # noqa: ANN401 - an httpx.Response; its JSON
    """The JSON body of ``response``, or ApiError naming ``what`` and the status."""
    if response.status_code >= 400:
        raise ApiError(f"{what}: HTTP {response.status_code}: {response.text[:300]}")
    return response.json()


class AdminApi:
    """The admin API (``/api/v1/admin``) through ``client`` with the admin token."""

    def __init__(self, client: Any, token: str) -> None:  # noqa: ANN401
        self.client, self.token = client, token
        self.headers = {"Authorization": f"Bearer {token}"}

    def request(self, method: str, path: str, body: object = None, **options: Any) -> Any:  # noqa: ANN401
        """The response to ``method`` ``/api/v1/admin{path}`` with the admin token."""
        url = f"{ADMIN_API}{path}"
        return self.client.request(method, url, json=body, headers=self.headers, **options)

    def call(self, method: str, path: str, body: object = None, **options: Any) -> Any:  # noqa: ANN401
        """The JSON answer to ``method`` ``/api/v1/admin{path}``, or ApiError."""
        return ok(self.request(method, path, body, **options), f"{method} {path}")


class ParticipantApi:
    """One participant of study ``slug``: joins through ``client``, then carries its token.

    ``admin_token`` joins as a simulated participant (a dry run's); ``external_id`` and
    ``params`` are the recruiter's (e.g. ``{"PROLIFIC_PID": ...}``).
    """

    def __init__(
        self,
        client: Any,  # noqa: ANN401
        slug: str,
        external_id: str | None = None,
        params: dict | None = None,
        *,
        admin_token: str | None = None,
    ) -> None:
        self.client, self.slug = client, slug
        body: dict = {"external_id": external_id, "params": params or {}}
        headers = {}
        if admin_token is not None:
            body["simulated"] = True
            headers = {"Authorization": f"Bearer {admin_token}", "X-Rdyn-Simulated": "1"}
        self.join = client.post(f"{API}/studies/{slug}/participants", json=body, headers=headers)
        joined = ok(self.join, "join")
        self.id: str = joined["participant_id"]
        self.token: str = joined["token"]
        self.headers = {"Authorization": f"Bearer {self.token}"}

    def get(self, path: str = "state") -> Any:  # noqa: ANN401
        """The response to GET ``/api/v1/participant/{path}``."""
        return self.client.get(f"{API}/participant/{path}", headers=self.headers)

    def post(self, path: str, body: object) -> Any:  # noqa: ANN401
        """The response to POST ``/api/v1/participant/{path}`` with the JSON ``body``."""
        return self.client.post(f"{API}/participant/{path}", json=body, headers=self.headers)

    def act(self, path: str, body: object) -> dict:
        """POST a participant action; the new state, or ApiError."""
        return ok(self.post(path, body), path)

    def state(self, timeout: float = 600.0, poll: float = 0.05) -> dict:
        """The state, read again (as the page does) while the next step is being prepared."""
        deadline = time.monotonic() + timeout
        while True:
            state = ok(self.get(), "state")
            if state["step"]["kind"] != "preparing":
                return state
            if time.monotonic() > deadline:
                raise ApiError(f"the next step was not ready after {timeout:.0f} s")
            time.sleep(poll)


class WithoutLifespan:
    """An ASGI wrapper of a running app that answers lifespan events itself.

    A ``TestClient`` used as a context manager sends ``lifespan.startup`` and, on exit,
    ``lifespan.shutdown``; the serving app's shutdown closes its background planner and
    resources (issue 11, item 1), so those events must never reach it.
    """

    def __init__(self, app) -> None:  # noqa: ANN001
        self.app = app

    async def __call__(self, scope, receive, send) -> None:  # noqa: ANN001
        if scope["type"] != "lifespan":
            await self.app(scope, receive, send)
            return
        while True:
            message = await receive()
            if message["type"] == "lifespan.startup":
                await send({"type": "lifespan.startup.complete"})
            elif message["type"] == "lifespan.shutdown":
                await send({"type": "lifespan.shutdown.complete"})
                return


def in_process_client(app, *, lifespan: bool = False):  # noqa: ANN001, ANN201
    """An httpx-style client calling ``app`` in this process; use it as a context manager.

    By default the app's lifespan is never entered or left (the app is already serving: a dry
    run started from the API). ``lifespan=True`` runs it, for an app made for this client alone
    (``rdyn dry-run`` without ``--base-url``).
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # starlette prefers httpx2; httpx works
        from fastapi.testclient import TestClient
    return TestClient(app if lifespan else WithoutLifespan(app))
