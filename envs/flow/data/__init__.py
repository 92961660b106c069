"""Flow datasets shipped with navrl (see docs/flow.md)."""
