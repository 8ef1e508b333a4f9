"""The typed rows that cross ``learning.compute`` are the ORM tables' columns, no more, no less."""

from __future__ import annotations

from dataclasses import fields

import pytest

from app.study.learning import RatingItemRow, SelectionRow, SnapshotRow
from app.study.learning.evidence import EvidenceRow
from app.study.models import ParticipantEvidence, PosteriorSnapshot, QuerySelection, RatingItem

# Columns the database or a later action fills, not the computed row.
NOT_COMPUTED = {
    "id", "participant_id", "created_at", "selected_at", "answered_at", "rt_ms", "events"
}  # fmt: skip


@pytest.mark.parametrize(
    ("row", "model"),
    [
        (SnapshotRow, PosteriorSnapshot),
        (SelectionRow, QuerySelection),
        (RatingItemRow, RatingItem),
        (EvidenceRow, ParticipantEvidence),
    ],
)
def test_row_fields_equal_the_tables_columns(row, model):
    columns = {c.name for c in model.__table__.columns} - NOT_COMPUTED
    assert [f.name for f in fields(row)] == [
        c.name for c in model.__table__.columns if c.name in columns
    ]


def test_a_row_round_trips_through_its_model():
    row = SelectionRow(
        query_index=3, db_query=7, acquisition="volume", score=None, rank=0, seconds=1
    )
    stored = QuerySelection(participant_id="p", **row.columns())
    assert SelectionRow(**{f.name: getattr(stored, f.name) for f in fields(row)}) == row
