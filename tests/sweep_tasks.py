"""Importable task functions for the sweep tests (worker processes must be able to import them)."""


def square(x: int) -> int:
    if x < 0:
        raise ValueError(f"negative input {x}")
    return x * x
