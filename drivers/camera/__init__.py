"""The camera device: base class and backends."""
