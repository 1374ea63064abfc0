"""Diagnostics reports (HTML) and thesis-style figures."""
