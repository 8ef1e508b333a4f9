"""rating items: what planning did (checks, redraws, demos tried) (issue 27)

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-25
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    """Apply this revision."""
    with op.batch_alter_table("rating_items", schema=None) as batch_op:
        batch_op.add_column(sa.Column("planning", sa.JSON(), nullable=True))


def downgrade() -> None:
    """Revert this revision."""
    with op.batch_alter_table("rating_items", schema=None) as batch_op:
        batch_op.drop_column("planning")
