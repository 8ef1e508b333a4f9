"""Fuzz the whole OpenAPI surface with schemathesis (issue 6): no 5xx, responses match their
schema. In-process (ASGI) against the real app on a migrated SQLite file with a seeded study;
admin routes get the admin token, participant routes a participant's token."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
)

from tests.web.helpers import ADMIN, Participant

pytestmark = pytest.mark.timeout(900)  # a hang catcher: about a minute on a quiet machine
MAX_EXAMPLES = 150  # per operation: the whole run stays around a minute
CHECKS = [not_a_server_error, response_schema_conformance, content_type_conformance]


def credentials_for(path: str, participant_headers: dict[str, str]) -> dict[str, str]:
    """The admin token for admin routes, the participant's token for participant routes."""
    if path.startswith("/api/v1/participant/"):
        return participant_headers
    return ADMIN


def fuzz(operation, participant_headers: dict[str, str]) -> None:  # noqa: ANN001
    """Run ``MAX_EXAMPLES`` generated requests against one operation (hypothesis shrinks)."""

    @given(case=operation.as_strategy())
    @settings(
        max_examples=MAX_EXAMPLES,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    def run(case) -> None:  # noqa: ANN001
        headers = credentials_for(case.path, participant_headers)
        case.call_and_validate(headers=headers, checks=CHECKS)

    run()


def test_api_never_fails_and_matches_its_schema(env) -> None:  # noqa: ANN001
    # (schemathesis' own pytest plugin does not run under pytest 9: operations are looped here)
    participant = Participant(env.client(), "fuzz")
    participant.to_learning()
    schema = schemathesis.openapi.from_asgi("/openapi.json", env.app)
    # a dry run starts up to 200 simulated participants in background threads: not fuzzed
    schema = schema.exclude(path_regex=r"/dry-run$", method="POST")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 15
    failures = []
    for operation in operations:
        try:
            fuzz(operation, participant.headers)
        except (Exception, BaseExceptionGroup) as exc:  # noqa: BLE001 - report every operation
            failures.append(f"{operation.method.upper()} {operation.path}: {exc}")
    assert not failures, "\n\n".join(failures)
