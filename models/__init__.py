"""Shipped models and their model cards (package data)."""
