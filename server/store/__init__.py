"""Durable store: runs, batches, sample chunks and analyses (SQLAlchemy 2; SQLite by default, Postgres by URL)."""

from .repository import FULL_MESSAGE, Store, is_store_full

__all__ = ["FULL_MESSAGE", "Store", "is_store_full"]
