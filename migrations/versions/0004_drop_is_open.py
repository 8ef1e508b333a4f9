"""studies.status only: drop studies.is_open (it duplicated status == 'open')"""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"


def upgrade() -> None:
    with op.batch_alter_table("studies", schema=None) as batch_op:
        batch_op.drop_column("is_open")


def downgrade() -> None:
    """Revert this revision (is_open again, from the status)."""
    with op.batch_alter_table("studies", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("is_open", sa.Boolean(), nullable=False, server_default=sa.false())
        )
    op.execute(sa.text("UPDATE studies SET is_open = (status = 'open')"))
    with op.batch_alter_table("studies", schema=None) as batch_op:
        batch_op.alter_column("is_open", server_default=None)
