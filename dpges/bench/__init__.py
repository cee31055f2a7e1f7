"""Benchmarks that ship with the package (each a config dataclass and a ``run_*(cfg) -> int``):
they print a table and write JSON; ``dpges bench`` calls them."""
