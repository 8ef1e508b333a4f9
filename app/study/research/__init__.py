"""The researcher's side: studies' administration and the read models (dashboard,
analysis, exports, monitoring, the data-quality summary)."""
