"""The paper's four benchmarks (section 5.1) as gymnasium environments."""


def register_all() -> None:
    """Register the benchmark ids with gymnasium (filled in by the environments issue)."""
