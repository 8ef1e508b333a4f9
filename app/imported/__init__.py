"""Imported worlds (issue 30): query databases from a lab's own files (rdyn import-queries)."""
