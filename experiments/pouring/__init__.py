"""Pouring experiments of thesis Section 7.4.2: scripted demonstrator, tasks, demonstration databases."""

__all__: list[str] = []
