"""The ft device: base class and backends."""
