"""Importable task functions for the sweep tests (worker processes must be able to import them)."""


def square(x: int) -> int:
    if x < 0:
        raise ValueError(f"negative input {x}")
    return x * x


def thread_settings(names: tuple[str, ...]) -> dict:
    """The worker's values of the environment variables ``names``."""
    import os

    return {name: os.environ.get(name) for name in names}
