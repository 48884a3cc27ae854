"""The toolchanger device: base class and backends."""
