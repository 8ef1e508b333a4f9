"""rating items: what planning did (checks, redraws, demos tried) (issue 27)"""

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"


def upgrade() -> None:
    with op.batch_alter_table("rating_items", schema=None) as batch_op:
        batch_op.add_column(sa.Column("planning", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("rating_items", schema=None) as batch_op:
        batch_op.drop_column("planning")
