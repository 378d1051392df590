"""Storage: SQLAlchemy models, engine, frame writer, datasets and export (the storage issue)."""
