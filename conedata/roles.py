"""The roles of the app's users, and which of them may do what (no imports: cli.py reads it at
start-up, app.auth checks the users file against it, conedata.labels applies it)."""

from __future__ import annotations

LABELER, REVIEWER, ADMIN = "labeler", "reviewer", "admin"
ROLES: tuple[str, ...] = (LABELER, REVIEWER, ADMIN)
# Who may edit another labeler's crop, and accept or return one: conedata.labels.saving, .review.
REVIEWER_ROLES: tuple[str, ...] = (REVIEWER, ADMIN)
