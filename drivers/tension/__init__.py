"""The tension device: base class and backends."""
