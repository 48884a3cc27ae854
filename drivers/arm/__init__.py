"""The arm device: base class and backends."""
